"""The package as a user installs it: the shipped data, and the wheel in a fresh venv.

Fast tests check the accessor of the shipped data (``epvajax.shipped_data``) and that the
package-data configuration of ``pyproject.toml`` ships every file of ``data/``. The slow
tests (the demo: the ``check`` tier) build the wheel from a copy of the source tree,
install it with the pinned versions (``constraints.txt``) into a new venv outside the
checkout, and from a folder outside the
checkout run ``epvajax --version``, the whole ``epvajax demo`` (the chapter-2 matrix and the
default fit of the shipped recordings) and a short ``epvajax fit`` on a shipped recording:
what breaks when the package finds its files next to a source checkout, or when a module
or data file is missing from the wheel.
"""

from __future__ import annotations

import fnmatch
import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

import epvajax

ROOT = Path(__file__).resolve().parent.parent
BENCH = ("bench_1200rpm_80psi.csv.gz", "bench_5000rpm_80psi.csv.gz")


# ----------------------------------------------------------------------------- shipped data


def test_shipped_data_finds_the_recordings():
    folder = epvajax.shipped_data()
    assert folder.is_dir()
    names = epvajax.shipped_recordings()
    assert set(BENCH) <= set(names)
    ch2 = epvajax.shipped_recordings("chapter2")
    assert len(ch2) == 18 and all(n.startswith("chapter2/ch2_") for n in ch2)
    assert set(ch2) <= set(names)
    path = epvajax.shipped_data(ch2[0])
    assert path.is_file() and path.parent.name == "chapter2"
    assert epvajax.shipped_data(BENCH[0]).stat().st_size > 100_000
    rec, meta = epvajax.read_bench_csv(path)
    assert meta["synthetic"] is True and rec.lift.size > 0


@pytest.mark.parametrize("name", ["missing.csv", "../pyproject.toml", "/etc/passwd", "",
                                  "chapter2"])
def test_shipped_data_rejects_what_is_not_a_shipped_file(name):
    with pytest.raises(epvajax.EpvaError) as err:
        epvajax.shipped_data(name)
    msg = str(err.value)
    assert "\n" not in msg and repr(name) in msg


def test_shipped_recordings_rejects_an_unknown_folder():
    with pytest.raises(epvajax.EpvaError, match="'nope'"):
        epvajax.shipped_recordings("nope")


def _package_data() -> tuple[dict[str, str], dict[str, list[str]]]:
    """``(package -> source folder, package -> globs)`` of pyproject.toml's setuptools table."""
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    dirs = dict(tool["package-dir"])
    for pkg in tool["packages"]:  # subpackages of a mapped package sit in its folder
        parent = next((p for p in dirs if pkg.startswith(p + ".")), None)
        if pkg not in dirs and parent:
            dirs[pkg] = os.path.join(dirs[parent], *pkg[len(parent) + 1:].split("."))
    return dirs, tool.get("package-data", {})


def test_every_data_file_is_package_data():
    dirs, globs = _package_data()
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    packages = set(tool["packages"])
    assert dirs["epvajax.data"] == "data"
    unshipped = []
    for f in sorted((ROOT / "data").rglob("*")):
        if not f.is_file() or "__pycache__" in f.parts or f.suffix in (".py", ".pyc"):
            continue
        folder = f.parent.relative_to(ROOT).as_posix()
        pkg = next((p for p, d in dirs.items() if Path(d).as_posix() == folder), None)
        if pkg is None or pkg not in packages or not any(
                fnmatch.fnmatch(f.name, g) for g in globs.get(pkg, ())):
            unshipped.append(f.relative_to(ROOT).as_posix())
    assert not unshipped, f"files of data/ that the wheel would not ship: {unshipped}"


# ----------------------------------------------------------------------------- the wheel


def _run(cmd, cwd, env, timeout=900, status=0) -> subprocess.CompletedProcess:
    """Run ``cmd``; on an exit status other than ``status`` fail with its output's tail."""
    p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    if p.returncode != status:
        pytest.fail(f"{' '.join(map(str, cmd))} exited {p.returncode}:\n"
                    f"{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
    return p


def _clean_env(**extra) -> dict[str, str]:
    """The environment without this checkout's venv or paths, plus ``extra``."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME", "PYTHONSTARTUP")}
    env.update(PYTHONNOUSERSITE="1", MPLBACKEND="Agg", PIP_DISABLE_PIP_VERSION_CHECK="1",
               **extra)
    return env


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """``(wheel, venv bin folder, work folder, env)``: the wheel built from a copy of the
    source tree and installed with constraints.txt into a fresh venv, all outside the
    checkout; ``env`` for the installed commands (their own caches)."""
    base = tmp_path_factory.mktemp("wheel")
    assert ROOT not in base.parents
    src = base / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    for name in ("epvajax", "fitting", "data"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    env = _clean_env()
    _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", base / "dist", src],
         base, env)
    (wheel,) = (base / "dist").glob("epvajax-*.whl")
    _run([sys.executable, "-m", "venv", base / "venv"], base, env)
    bin_ = base / "venv" / "bin"
    _run([bin_ / "python", "-m", "pip", "install", "-q", "-c", ROOT / "constraints.txt",
          wheel], base, env)
    work = base / "work"
    work.mkdir()
    return wheel, bin_, work, _clean_env(XDG_CACHE_HOME=str(base / "cache"))


@pytest.mark.slow
def test_wheel_contents_and_metadata(installed):
    wheel = installed[0]
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        meta = z.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    for f in BENCH + ("README.md", "__init__.py"):
        assert f"epvajax/data/{f}" in names
    assert sum(n.startswith("epvajax/data/chapter2/ch2_") for n in names) == 18
    assert "epvajax/fitting/__init__.py" in names and "epvajax/_data.py" in names
    assert not any(n.startswith(("data/", "fitting/", "tests/")) for n in names)
    assert f"Version: {epvajax.__version__}" in meta
    assert "License-Expression: MIT" in meta
    requires = [ln.split(":", 1)[1].strip() for ln in meta.splitlines()
                if ln.startswith("Requires-Dist:") and "extra ==" not in ln]
    names_ = {r.split("<")[0].split(">")[0].split("=")[0].strip() for r in requires}
    assert {"jax", "diffrax", "equinox", "optax", "optimistix", "numpy", "matplotlib",
            "tqdm"} <= names_
    assert not names_ & {"lineax", "jaxtyping"}
    assert not any("==" in r for r in requires), requires


@pytest.mark.slow
def test_installed_package_runs_outside_the_checkout(installed):
    _, bin_, work, env = installed
    p = _run([bin_ / "epvajax", "--version"], work, env)
    assert p.stdout.strip() == f"epvajax {epvajax.__version__}"
    code = ("import sys, epvajax, epvajax.fitting; "
            "print(epvajax.__file__); print(epvajax.shipped_data()); "
            "print(len(epvajax.shipped_recordings())); print('matplotlib' in sys.modules)")
    out = _run([bin_ / "python", "-c", code], work, env).stdout.split("\n")
    site = bin_.parent / "lib"
    assert Path(out[0]).is_relative_to(site) and Path(out[1]).is_relative_to(site)
    assert int(out[2]) == len(epvajax.shipped_recordings())
    assert out[3] == "False"  # matplotlib is imported only to plot


@pytest.mark.check
def test_installed_demo(installed):
    _, bin_, work, env = installed
    out = work / "demo"
    p = _run([bin_ / "epvajax", "demo", "--out", out, "--quiet"], work, env)
    assert "converged" in p.stdout
    rows = json.loads((out / "ch2_matrix.json").read_text())
    assert len(rows) == 18 and all(r["peak_lift_mm"] > 1 for r in rows)
    assert (out / "ch2_matrix.png").stat().st_size > 10_000
    assert (out / "fit_report.png").stat().st_size > 10_000
    doc = json.loads((out / "fit_result.json").read_text())
    site = bin_.parent / "lib"
    assert sorted(Path(f).name for f in doc["files"]) == sorted(BENCH)
    assert all(Path(f).is_relative_to(site) for f in doc["files"])
    assert doc["converged"]
    truth = epvajax.read_bench_csv(ROOT / "data" / BENCH[0])[1]["true_parameters"]
    for name, est in doc["parameters"].items():  # the shipped data's truths (data/README.md)
        lo, hi = est["ci95"]
        assert lo - 3 * est["stderr"] < truth[name] < hi + 3 * est["stderr"], (name, est)
    assert 0.013 < doc["rmse_mm"] < 0.017  # the recordings' 15 um noise


@pytest.mark.slow
def test_installed_fit_of_a_shipped_recording(installed):
    _, bin_, work, env = installed
    code = f"import epvajax; print(*(epvajax.shipped_data(f) for f in {BENCH!r}))"
    recs = _run([bin_ / "python", "-c", code], work, env).stdout.split()
    res, fig = work / "fit.json", work / "fit.png"
    # The demo's fit problem (its compiled programs are in the cache the demo left), named
    # by the files' installed paths. 2 iterations stop short of convergence: exit status 3
    # (`epvajax fit --help`), the result and the figure written all the same.
    p = _run([bin_ / "epvajax", "fit", *recs, "--max-iter", "2", "--out", res, "--plot", fig,
              "--quiet"], work, env, status=3)
    assert f"wrote {res}" in p.stdout and "Traceback" not in p.stderr
    doc = json.loads(res.read_text())
    assert doc["iterations"] == 2 and not doc["converged"] and doc["files"] == recs
    assert set(doc["parameters"]) == {"c_f", "cd_in", "cd_out", "alpha_p"}
    assert fig.stat().st_size > 10_000
    bad = subprocess.run([bin_ / "epvajax", "fit", work / "missing.csv"], cwd=work, env=env,
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and bad.stderr.startswith("epvajax: error: ")
    assert "Traceback" not in bad.stderr
