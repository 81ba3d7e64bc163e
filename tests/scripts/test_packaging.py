"""The installed package (``pip install .``, not editable): the wheel built from the tree holds every module and
every file the commands open beside them (the kept checkpoints and their training statistics, the demo's real
recording and its licence), and none of the tests, benchmarks or caches; the demo finds its files in that layout."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("cmax", "eval", "learned", "scripts")


def _pyproject() -> dict:
    try:
        import tomllib
    except ImportError:  # Python 3.10: the package requires the backport there
        import tomli as tomllib

    with open(ROOT / "pyproject.toml", "rb") as fh:
        return tomllib.load(fh)


def test_every_package_of_the_tree_is_listed():
    """pyproject.toml lists its packages (a find would miss the demo's data package): one added to the tree but
    not to the list would be left out of the wheel."""
    setup = _pyproject()["tool"]["setuptools"]
    found = {".".join(p.parent.relative_to(ROOT).parts) for top in PACKAGES for p in (ROOT / top).rglob("*.py")
             if "__pycache__" not in p.parts}
    found |= {".".join(p.relative_to(ROOT).parts) for top in PACKAGES for p in (ROOT / top).rglob("*")  # data
              if p.is_dir() and p.name != "__pycache__" and not p.name.startswith(".")
              and any(q.is_file() for q in p.iterdir())}
    assert set(setup["packages"]) == found | set(setup.get("package-dir", {}))


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel built (setuptools' own backend, no network) from a copy of the tree into which numba and Python
    caches and a hypothesis database were put, as a working clone has them."""
    setuptools = pytest.importorskip("setuptools")
    (needed,) = (int(r.split(">=")[1].split(".")[0]) for r in _pyproject()["build-system"]["requires"]
                 if re.match(r"setuptools\s*>=", r))
    if int(setuptools.__version__.split(".")[0]) < needed:
        pytest.skip(f"setuptools {setuptools.__version__} here; pyproject.toml's build needs >= {needed}")
    tree = tmp_path_factory.mktemp("tree")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, tree / name)
    for top in (*PACKAGES, "tests/data"):
        shutil.copytree(ROOT / top, tree / top, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for cache in (tree / "cmax" / "__pycache__", tree / "eval" / "simulator" / "__pycache__",
                  tree / "learned" / "__pycache__"):
        cache.mkdir()
        for name in ("ops.kernel-10.py311.nbi", "ops.kernel-10.py311.1.nbc", "ops.numba-deps",
                     "ops.cpython-311.pyc"):
            (cache / name).write_bytes(b"cache")
    (tree / "tests" / "data" / ".hypothesis").mkdir()
    (tree / "tests" / "data" / ".hypothesis" / "examples.bin").write_bytes(b"cache")
    out = tmp_path_factory.mktemp("wheel")
    build = f"from setuptools import build_meta; build_meta.build_wheel({str(out)!r})"
    done = subprocess.run([sys.executable, "-c", build], cwd=tree, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    (found,) = out.glob("*.whl")
    (out / "build.log").write_text(done.stdout + done.stderr)
    return found


def test_the_build_has_no_deprecated_configuration(wheel):
    """setuptools names a date after which a deprecated pyproject.toml setting no longer builds (``pip install .``
    takes the newest setuptools that ``build-system.requires`` allows)."""
    log = (wheel.parent / "build.log").read_text()
    assert "DeprecationWarning" not in log, log[log.find("DeprecationWarning") - 200:][:1500]


def test_the_wheel_holds_the_modules_and_the_files_the_commands_open(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
    modules = {p.relative_to(ROOT).as_posix() for top in PACKAGES for p in (ROOT / top).rglob("*.py")
               if "__pycache__" not in p.parts}
    assert modules <= names, sorted(modules - names)
    checkpoints = sorted((ROOT / "learned" / "checkpoints").glob("*.pt"))
    assert checkpoints
    needed = {f"learned/checkpoints/{p.name}" for p in checkpoints}
    needed |= {f"learned/checkpoints/{p.stem}_training_stats.json" for p in checkpoints
               if p.with_name(p.stem + "_training_stats.json").is_file()}
    needed |= {"learned/checkpoints/README.md", "scripts/demo_data/davis346_sample.npz",
               "scripts/demo_data/LICENSE-davis346_sample"}
    assert needed <= names, sorted(needed - names)

    def stray(name: str) -> bool:
        parts = name.split("/")
        return (parts[0] not in PACKAGES and not parts[0].endswith(".dist-info")) or "__pycache__" in parts \
            or any(p.startswith(".") for p in parts) or name.endswith((".nbi", ".nbc", ".pyc", ".numba-deps"))

    assert not sorted(filter(stray, names)), sorted(filter(stray, names))


def _install(wheel: Path, tmp_path: Path) -> Path:
    """The wheel unpacked as pip installs it (``.../site-packages``); returns that folder."""
    site = tmp_path / "lib" / "site-packages"
    with zipfile.ZipFile(wheel) as z:
        z.extractall(site)
    return site


def test_the_demo_finds_its_files_in_the_installed_layout(wheel, tmp_path):
    """Unpacked as pip installs it, run from another folder: the checkpoints, the egomotion + depth network's
    training statistics and the real recording are the package's own files."""
    site = _install(wheel, tmp_path)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    code = ("import scripts.demo as d\n"
            "ego = d.default_egodepth_checkpoint()\n"
            "stats = ego.with_name(ego.stem + '_training_stats.json')\n"
            "for p in (d.default_checkpoint(), ego, stats, d.REAL_RECORDING):\n"
            "    print(p.resolve(), p.is_file())\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=elsewhere, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(site), "XDG_CACHE_HOME": str(tmp_path / "cache")})
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert len(lines) == 4
    for line in lines:
        path, exists = line.rsplit(" ", 1)
        assert Path(path).is_relative_to(site.resolve()) and exists == "True", line
    assert list(elsewhere.iterdir()) == []


def test_python_3_10_gets_the_toml_reader():
    """``requires-python`` allows 3.10, whose standard library has no tomllib: ``cmax train --config cfg.toml``
    (learned.train.TrainConfig.from_toml) needs the tomli backport there, so the package requires it on 3.10."""
    requirements = pytest.importorskip("packaging.requirements")
    specifiers = pytest.importorskip("packaging.specifiers")
    project = _pyproject()["project"]
    if not specifiers.SpecifierSet(project["requires-python"]).contains("3.10"):
        pytest.skip(f"requires-python {project['requires-python']}: no Python 3.10")
    reqs = [requirements.Requirement(r) for r in project["dependencies"]]
    tomli = [r for r in reqs if r.name == "tomli"]
    assert len(tomli) == 1 and tomli[0].marker is not None
    assert tomli[0].marker.evaluate({"python_version": "3.10"})
    assert not tomli[0].marker.evaluate({"python_version": "3.11"})


def test_the_installed_kernels_cache_outside_site_packages(wheel, tmp_path):
    """numba's cache files (and the stale-cache guard's stamps) of an installed copy go to the user-wide cache:
    beside the modules pip knows nothing of them, ``pip uninstall`` left them, and the folders they kept made
    ``eval`` an empty namespace package that shadowed a later editable install (``cmax simulate``: ImportError)."""
    site = _install(wheel, tmp_path)
    cache = tmp_path / "cache"
    code = ("import numpy as np\n"
            "from cmax.stereo_matching import _integral\n"
            "out = np.zeros((4, 5))\n"
            "_integral(np.ones((3, 4)), out)\n"
            "from eval.simulator.dvs import _count\n"
            "print(out[-1, -1], _count(np.zeros(2), np.arange(2), np.ones(2), np.ones(2), np.ones(2)))\n")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(PYTHONPATH=str(site), XDG_CACHE_HOME=str(cache), PYTHONDONTWRITEBYTECODE="1")
    done = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300,
                          env=env)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["12.0", "4"]
    (record,) = site.glob("*.dist-info/RECORD")
    listed = {line.split(",")[0] for line in record.read_text().splitlines()}
    unlisted = sorted(p.relative_to(site).as_posix() for p in site.rglob("*") if p.is_file()
                      and p.relative_to(site).as_posix() not in listed)
    assert unlisted == []  # pip uninstall removes all of it
    written = {p.name.split(".")[0] for p in cache.rglob("*.nbi")}
    assert {"stereo_matching", "dvs"} <= written, sorted(cache.rglob("*"))
