"""The stale-cache guard of ``cmax._numba_setup``: a cached kernel whose callee in another module changed
is recompiled (numba itself checks each kernel against its own file only)."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import pytest

from cmax._numba_setup import _imported_modules, drop_stale_caches

ROOT = Path(__file__).resolve().parents[2]


def _write_package(tmp: Path, guard: bool) -> Path:
    pkg = tmp / "stalepkg"
    pkg.mkdir()
    guard_line = 'drop_stale_caches(os.path.dirname(os.path.abspath(__file__)), "stalepkg")' if guard else "pass"
    (pkg / "__init__.py").write_text(f"import os\nfrom cmax._numba_setup import drop_stale_caches\n{guard_line}\n")
    (pkg / "a.py").write_text("from numba import njit\n\n\n@njit(cache=True)\ndef value():\n    return 1\n")
    (pkg / "b.py").write_text("from numba import njit\n\nfrom .a import value\n\n\n@njit(cache=True)\n"
                              "def caller():\n    return value() + 0\n")
    (pkg / "c.py").write_text("from numba import njit\n\n\n@njit(cache=True)\ndef other():\n    return 7\n")
    return pkg


def _run(tmp: Path) -> str:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["PYTHONPATH"] = os.pathsep.join([str(tmp), str(ROOT)])
    out = subprocess.run([sys.executable, "-c", "from stalepkg.b import caller; from stalepkg.c import other; "
                          "print(caller(), other())"], cwd=tmp, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def _cache_files(pkg: Path, module: str) -> dict[str, int]:
    return {f.name: f.stat().st_mtime_ns for f in (pkg / "__pycache__").glob(module + ".*.nb[ic]")}


@pytest.mark.parametrize("guard", [False, True], ids=["numba alone", "with the guard"])
def test_a_callee_edit_reaches_its_cached_caller(tmp_path, guard):
    pkg = _write_package(tmp_path, guard)
    assert _run(tmp_path) == "1 7"
    assert _cache_files(pkg, "b") and _cache_files(pkg, "c")
    c_files = _cache_files(pkg, "c")
    (pkg / "a.py").write_text((pkg / "a.py").read_text().replace("return 1", "return 2"))
    if not guard:
        # the hole the guard closes: numba reloads b's cached code, which holds the old callee
        assert _run(tmp_path) == "1 7", "numba now recompiles callers itself; the guard may be unneeded"
        return
    assert _run(tmp_path) == "2 7"
    assert _cache_files(pkg, "c") == c_files  # a module that does not import a kept its cache
    b_files = _cache_files(pkg, "b")
    assert b_files
    assert _run(tmp_path) == "2 7"
    assert _cache_files(pkg, "b") == b_files  # nothing changed: the cache is reused, not rebuilt


def test_unknown_cache_files_are_dropped_and_stamps_written(tmp_path):
    pkg = tmp_path / "p"
    (pkg / "__pycache__").mkdir(parents=True)
    (pkg / "k.py").write_text("from numba import njit\n\n\n@njit(cache=True)\ndef f():\n    return 0\n")
    (pkg / "plain.py").write_text('"""mentions cache=True in prose only"""\n')
    for name in ("k.f-4.py311.nbi", "k.f-4.py311.1.nbc", "plain.x-1.py311.nbi", "kk.f-4.py311.nbi"):
        (pkg / "__pycache__" / name).write_bytes(b"")
    assert sorted(drop_stale_caches(pkg, "p")) == ["k.f-4.py311.1.nbc", "k.f-4.py311.nbi"]
    assert sorted(f.name for f in (pkg / "__pycache__").iterdir()) == ["k.numba-deps", "kk.f-4.py311.nbi",
                                                                       "plain.x-1.py311.nbi"]
    (pkg / "__pycache__" / "k.f-4.py311.nbi").write_bytes(b"")
    assert drop_stale_caches(pkg, "p") == []  # unchanged sources: nothing deleted
    assert drop_stale_caches(tmp_path / "missing", "missing") == []


def test_imported_modules():
    src = textwrap.dedent("""\
        from .loss_kernels import TimestampLoss, _ts_loss_kernel
        from cmax.patch_model import PatchGrid
        from . import _numba_setup, events as ev
        from numpy import array
        import cmax.camera
            from .inner import thing
        """)
    assert _imported_modules(src, "cmax") == {"loss_kernels", "patch_model", "_numba_setup", "events", "inner"}
    assert _imported_modules("from eval.simulator.camera import x\n", "eval.simulator") == {"camera"}


def test_cache_folder_fallback_where_numba_could_write_none(tmp_path, monkeypatch):
    """A read-only install run by a user without a writable home: numba's cache goes to a per-user
    temporary folder instead of failing ("no locator available"); otherwise nothing is changed."""
    from cmax import _numba_setup as setup

    # _can_write_under: a path that could be created under a writable folder, not under a file
    assert setup._can_write_under(str(tmp_path / "a" / "b"))
    (tmp_path / "file").write_text("x")
    assert not setup._can_write_under(str(tmp_path / "file" / "sub"))
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    assert setup._cache_fallback() is None  # this checkout's __pycache__ is writable
    monkeypatch.setattr(setup, "_can_write_under", lambda path: False)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    fallback = setup._cache_fallback()
    assert fallback is not None and Path(fallback).parent == tmp_path
    assert Path(fallback).stat().st_mode & 0o777 == 0o700  # private: numba loads pickles from it
    Path(fallback).chmod(0o777)  # a folder others can write to is not used
    assert setup._cache_fallback() is None
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))  # the user's own choice is kept
    assert setup._cache_fallback() is None
