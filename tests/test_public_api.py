"""The public API's boundaries, checked on the source (``ast``, nothing executed but imports):

- the CLI, fitting/, experiments/ and benchmarks/ import no private module or name of
  epvajax (a ``_name`` module of epvajax or of a subpackage), except a package's own
  private modules;
- every function and class of the public surface (the names each public package's
  ``__init__`` binds) has a docstring;
- the layers hold: no import goes from a lower layer to a higher one, no two subpackages of
  one layer import each other in a circle, and no modules import each other in a circle.
"""

from __future__ import annotations

import ast
import functools
import importlib
import importlib.util
import inspect
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: Folders whose code may use only the public names of epvajax.
PUBLIC_ONLY = ("epvajax/cli", "fitting", "experiments", "benchmarks")

#: Layer of each part of the package, lowest first; the root ``epvajax/__init__.py`` is the
#: facade that re-exports the layers up to the sweeps, and is used by fitting and the CLI.
LAYERS = {
    "_data": 0, "_errors": 0, "_io": 0, "_operating": 0, "_params": 0, "_sharding": 0,
    "units": 0,
    "lsq": 0, "_progress": 0,
    "_solver": 1,
    "level_one": 2, "level_two": 2,
    "bench": 3, "intake": 3, "exhaust": 3,
    "sweeps": 4,
    "": 5,  # the facade, epvajax/__init__.py
    "fitting": 6,
    "design": 6.5,  # the bench design: uses the fit's model
    "tune": 6.5,  # gradient tuning of the controllers: uses the loops and the facade
    "cli": 7,
    "__main__": 8,  # python -m epvajax: runs the CLI
}

#: Calls whose first argument, a string literal, names a module to import.
IMPORT_CALLS = ("import_module", "find_spec", "__import__")


# ----------------------------------------------------------------------------- parsing


def module_name(path: Path) -> str | None:
    """The dotted module name of a file of the package (``fitting/`` installs as
    ``epvajax.fitting``); ``None`` for a script outside it."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[0] == "fitting":
        parts = ["epvajax", "fitting", *parts[1:]]
    elif parts[0] != "epvajax":
        return None
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def own_package(path: Path) -> str | None:
    """The package a file belongs to (itself, for an ``__init__.py``)."""
    name = module_name(path)
    if name is None or path.name == "__init__.py":
        return name
    return name.rpartition(".")[0]


def _is_private(part: str) -> bool:
    return part.startswith("_") and not (part.startswith("__") and part.endswith("__"))


def _absolute(node: ast.ImportFrom, package: str | None) -> str | None:
    """The absolute module of a ``from ... import``; ``None`` for a relative import in a
    file outside the package (among scripts of experiments/ or benchmarks/, never into
    epvajax)."""
    if node.level == 0:
        return node.module
    if package is None:
        return None
    base = package.split(".")
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports(path: Path, source: str | None = None):
    """Every import in a file (its text, or ``source`` given for it), module- and
    function-level, as ``(line, module, names, text)``: ``module`` the absolute module
    imported from (``None`` for a relative import outside epvajax), ``names`` the names
    taken from it (``()`` for ``import a.b`` and for ``importlib.import_module("a.b")``-style
    calls with a string literal)."""
    if source is None:
        source = path.read_text(encoding="utf-8")
    tree = ast.parse(source, filename=str(path))
    package = own_package(path)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, (), ast.unparse(node)
        elif isinstance(node, ast.ImportFrom):
            names = tuple(a.name for a in node.names)
            yield node.lineno, _absolute(node, package), names, ast.unparse(node)
        elif isinstance(node, ast.Call) and node.args:
            f = node.func
            fname = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)
            arg = node.args[0]
            if (fname in IMPORT_CALLS and isinstance(arg, ast.Constant)
                    and isinstance(arg.value, str)):
                yield node.lineno, arg.value, (), ast.unparse(node)


def private_imports(path: Path, source: str | None = None) -> list[str]:
    """The imports of a private module or name of epvajax (not the file's own package's
    private modules), as ``file:line: statement``."""
    package = own_package(path)
    rel = path.relative_to(ROOT)
    out = []
    for line, module, names, text in imports(path, source):
        if module is None:
            continue
        parts = module.split(".")
        if parts[0] != "epvajax":
            continue
        targets = [parts] + [parts + [n] for n in names if n != "*"]
        for target in targets:
            bad = [i for i in range(1, len(target)) if _is_private(target[i])]
            if any(not _inside(".".join(target[:i]), package) for i in bad):
                out.append(f"{rel}:{line}: {text}")
                break
    return out


def _inside(module: str, package: str | None) -> bool:
    """Whether ``module`` is ``package`` or inside it."""
    return package is not None and (module == package or module.startswith(package + "."))


def _py_files(*folders: str) -> list[Path]:
    return sorted(p for f in folders for p in (ROOT / f).rglob("*.py"))


# ----------------------------------------------------------------------------- private imports


@pytest.mark.parametrize(
    "rel, source, flagged",
    [
        ("epvajax/cli/_x.py", "from ._common import add_param_args", False),
        ("epvajax/cli/_x.py", "from . import _fit", False),
        ("epvajax/cli/_x.py", "from epvajax.cli._control_exhaust import add_parsers", False),
        ("epvajax/cli/_x.py", "from epvajax.bench import read_bench_csv", False),
        ("epvajax/cli/_x.py", "from epvajax import EpvaError, __version__", False),
        ("epvajax/cli/_x.py", "from .._errors import EpvaError", True),
        ("epvajax/cli/_x.py", "from ..bench._csv import Recording", True),
        ("epvajax/cli/_x.py", "from .. import _io", True),
        ("epvajax/cli/_x.py", "def f():\n    from epvajax.level_one._plots import p\n", True),
        ("epvajax/cli/_x.py", "import importlib\nimportlib.import_module('epvajax._io')", True),
        ("epvajax/cli/_x.py", "import importlib.util\nimportlib.util.find_spec('epvajax._x')",
         True),
        ("epvajax/cli/_x.py", "from epvajax.level_one import _finite_or_none", True),
        ("fitting/_x.py", "from ._fit import fit", False),
        ("fitting/_x.py", "from ._model import _RES_JIT", False),
        ("fitting/_x.py", "from .._errors import EpvaError", True),
        ("fitting/_x.py", "from epvajax import EpvaError", False),
        ("experiments/x.py", "import epvajax.fitting._fit as F", True),
        ("experiments/x.py", "from epvajax import _io", True),
        ("experiments/x.py", "from epvajax.fitting import fit", False),
        ("experiments/x.py", "from _truth import truth", False),
        ("experiments/x.py", "from ._truth import truth", False),
    ],
)
def test_private_import_checker(rel, source, flagged):
    found = private_imports(ROOT / rel, source)
    assert bool(found) == flagged, found


@pytest.mark.parametrize("folder", PUBLIC_ONLY)
def test_no_private_imports(folder):
    bad = [v for p in _py_files(folder) for v in private_imports(p)]
    assert not bad, "imports of private modules or names of epvajax:\n" + "\n".join(bad)


# ----------------------------------------------------------------------------- docstrings


def _public_packages() -> list[str]:
    """Every public package of epvajax: an ``__init__.py`` with no private part in its
    name (``epvajax``, ``epvajax.level_one``, ..., ``epvajax.fitting``, ``epvajax.cli``)."""
    names = []
    for p in _py_files("epvajax", "fitting"):
        name = module_name(p)
        if p.name == "__init__.py" and not any(_is_private(part) for part in name.split(".")):
            names.append(name)
    return sorted(names)


def _bound_names(module: str) -> list[str]:
    """The public names a module's source binds at top level: imported (``from x import
    a as a``) or defined (functions, classes)."""
    path = importlib.util.find_spec(module).origin
    tree = ast.parse(Path(path).read_text(encoding="utf-8"))
    out = []
    for node in tree.body:
        if isinstance(node, ast.ImportFrom):
            out += [a.asname or a.name for a in node.names]
        elif isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            out.append(node.name)
    return [n for n in out if not n.startswith("_") and n != "*"]


def _documented(name: str, obj) -> bool:
    if isinstance(obj, functools.partial):
        obj = obj.func
    doc = obj.__doc__
    if not doc and hasattr(obj, "__wrapped__"):
        doc = obj.__wrapped__.__doc__
    if not doc or not doc.strip():
        return False
    # dataclasses and namedtuples without a docstring get their signature as __doc__
    return not (inspect.isclass(obj) and doc.startswith(f"{obj.__name__}("))


def _undocumented() -> list[str]:
    out = []
    for module in _public_packages():
        mod = importlib.import_module(module)
        for name in _bound_names(module):
            obj = getattr(mod, name)
            if inspect.ismodule(obj):
                continue
            if not (inspect.isclass(obj) or inspect.isroutine(obj)
                    or hasattr(obj, "__wrapped__") or isinstance(obj, functools.partial)):
                continue  # constants and other values carry no docstring of their own
            if not _documented(name, obj):
                out.append(f"{module}.{name}")
    return sorted(set(out))


def test_public_surface_documented():
    missing = _undocumented()
    assert not missing, "public functions/classes without a docstring:\n" + "\n".join(missing)


# ----------------------------------------------------------------------------- layers


def _all_modules() -> dict[str, Path]:
    return {module_name(p): p for p in _py_files("epvajax", "fitting")}


def _part(module: str) -> str:
    """The part of the package a module belongs to (``""`` for the facade)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _edges(modules: dict[str, Path]):
    """``(importer, imported module, line, text)`` for every import between modules of the
    package; ``from pkg import sub`` counts as importing the submodule ``pkg.sub``."""
    for name, path in modules.items():
        for line, module, names, text in imports(path):
            if module is None or module.split(".")[0] != "epvajax":
                continue
            subs = [f"{module}.{n}" for n in names if f"{module}.{n}" in modules]
            targets = subs if subs and len(subs) == len(names) else [module, *subs]
            for target in targets:
                yield name, target, line, text


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one node (or a self-loop)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph.get(v, ()):
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_cycle_finder():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"d"}, "e": {"a"}, "f": set()}
    assert _cycles(graph) == [["a", "b", "c"], ["d"]]


def test_layer_table_covers_the_package():
    unknown = sorted({_part(m) for m in _all_modules()} - set(LAYERS))
    assert not unknown, f"parts of the package with no layer in LAYERS: {unknown}"


def test_no_import_from_a_lower_layer_to_a_higher_one():
    modules = _all_modules()
    bad = []
    for a, b, line, text in _edges(modules):
        la, lb = LAYERS.get(_part(a)), LAYERS.get(_part(b))
        if la is not None and lb is not None and lb > la:
            bad.append(f"{modules[a].relative_to(ROOT)}:{line}: {text} (layer {la} "
                       f"{_part(a) or 'epvajax'} -> layer {lb} {_part(b) or 'epvajax'})")
    assert not bad, "imports from a lower layer to a higher one:\n" + "\n".join(bad)


def test_no_circle_between_subpackages_of_one_layer():
    graph: dict[str, set[str]] = {}
    for a, b, _, _ in _edges(_all_modules()):
        pa, pb = _part(a), _part(b)
        if pa != pb and LAYERS.get(pa) == LAYERS.get(pb):
            graph.setdefault(pa, set()).add(pb)
    assert not _cycles(graph), f"subpackages importing each other: {_cycles(graph)}"


def test_no_import_cycle_between_modules():
    graph: dict[str, set[str]] = {}
    for a, b, _, _ in _edges(_all_modules()):
        graph.setdefault(a, set()).add(b)
    cycles = _cycles(graph)
    assert not cycles, "modules importing each other in a circle:\n" + "\n".join(
        " -> ".join(c) for c in cycles
    )
