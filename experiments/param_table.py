"""Print the parameter table (name, unit, valid range, the presets' values, source) as
Markdown, and with ``--write`` put it into docs/MODEL.md between the PARAM-TABLE markers.

Run: ``.venv/bin/python experiments/param_table.py --write``
"""

import argparse

import epvajax as e

MARK = "<!-- PARAM-TABLE -->"


def range_text(name: str) -> str:
    """The range of ``name`` with the relations bounding it, e.g. ``(0, 1], >= 1/gas_k``."""
    rels = [r.text.split(" ", 1)[1] for r in e.PARAM_RELATIONS if r.name == name]
    return ", ".join([e.PARAM_INFO[name].range.describe(), *rels])


def table() -> str:
    presets = list(e.PRESETS)
    vals = {p: e.params_to_dict(e.default_params(p)) for p in presets}
    head = ("| name | unit | range | " + " | ".join(presets)
            + " | meaning | source or reasoning |")
    lines = [head, "|" + "---|" * (5 + len(presets))]
    for name in e.PARAM_NAMES:
        unit, desc, src, _ = e.PARAM_INFO[name]
        cells = " | ".join(f"{vals[p][name]:.6g}" for p in presets)
        lines.append(f"| `{name}` | {unit} | {range_text(name)} | {cells} | {desc} | {src} |")
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    t = table()
    if not args.write:
        print(t)
        return
    path = "docs/MODEL.md"
    text = open(path, encoding="utf-8").read()
    head, _, rest = text.partition(MARK)
    tail = rest.partition(MARK)[2] if MARK in rest else rest  # replace an earlier table
    open(path, "w", encoding="utf-8").write(head + MARK + "\n\n" + t + "\n" + MARK + tail)
    print(f"wrote the table into {path}")


if __name__ == "__main__":
    main()
