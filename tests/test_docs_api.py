"""The API reference lists exactly the public names of each package.

The pages under ``docs/api/`` name their members explicitly (mkdocstrings does not follow
``from ._x import name as name`` re-exports): a name exported but not listed would be
missing from the reference, and a listed name that no longer exists is skipped silently.
"""

import ast
import importlib
import inspect
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGES = sorted((ROOT / "docs" / "api").glob("*.md"))


def _page_members(path):
    """``(module name, listed members)`` of the one ``::: module`` block of a page."""
    text = path.read_text()
    module = re.search(r"^::: (\S+)", text, re.M).group(1)
    members = re.findall(r"^ {8}- (\S+)\s*$", text, re.M)
    return module, members


def _public_names(module_name):
    """Names a user reaches: a package's re-exports, or a plain module's own definitions."""
    name = "epvajax.fitting" if module_name == "fitting" else module_name
    mod = importlib.import_module(name)
    if hasattr(mod, "__path__"):  # a package: what its __init__ binds
        return {n for n in vars(mod) if not n.startswith("_")
                and not inspect.ismodule(getattr(mod, n))}
    tree = ast.parse(pathlib.Path(mod.__file__).read_text())
    names = set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            for t in targets:
                for n in ast.walk(t):
                    if isinstance(n, ast.Name) and n.id.isupper():
                        names.add(n.id)
    return {n for n in names if not n.startswith("_")}


def test_every_package_has_a_reference_page():
    documented = {_page_members(p)[0] for p in PAGES}
    assert {"epvajax", "epvajax.level_one", "epvajax.level_two", "epvajax.bench",
            "epvajax.intake", "epvajax.exhaust", "epvajax.sweeps", "fitting",
            "epvajax.units", "epvajax.lsq"} <= documented


@pytest.mark.parametrize("page", PAGES, ids=[p.stem for p in PAGES])
def test_reference_page_lists_the_public_names(page):
    module, members = _page_members(page)
    public = _public_names(module)
    assert sorted(set(members) - public) == [], f"{page.name} lists names that do not exist"
    assert sorted(public - set(members)) == [], f"{page.name} misses public names"
