"""numba configuration shared by every kernel module (imported before any kernel is compiled).

numba's OpenMP threading layer makes processes forked after its first parallel call die (DataLoader
workers, multiprocessing pools). The ``workqueue`` layer has no such problem and is always present,
so it is the default here; a user who sets ``NUMBA_THREADING_LAYER`` keeps their choice. Kernels
never rely on numba's global thread count: those that run in parallel take ``num_threads`` as an
argument and split their work into that many chunks with private buffers.

numba's on-disk cache (``cache=True``) checks each kernel against its own file only, but a compiled
kernel holds a copy of every kernel it calls: after an edit to ``loss_kernels.py`` the cached kernels
of ``fused_bfgs.py`` ran the old callee (out-of-range indexing, a segfault here once).
:func:`drop_stale_caches` closes that hole: every module with cached kernels gets a fingerprint of its
own source and of the package modules it imports (transitively), kept beside its cache files; where the
fingerprint changed, that module's cache files are deleted before any kernel runs, so numba recompiles
them. It runs for ``cmax`` when this module is imported, and for ``eval.simulator`` from its package.

An installed copy (``pip install .``: the packages in a ``site-packages`` folder) keeps its kernels' cache files in
numba's user-wide cache (``~/.cache/numba``) instead of beside its modules: pip knows nothing of files written
there, so ``pip uninstall`` left them, and the folders they kept (``site-packages/eval/simulator/__pycache__``) made
``eval`` an empty namespace package that shadowed a later editable install of the project (``cmax simulate``:
ImportError). ``NUMBA_CACHE_DIR`` still comes first; other libraries' kernels keep numba's own choice.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

os.environ.setdefault("NUMBA_THREADING_LAYER", "workqueue")


def _can_write_under(path: str) -> bool:
    """Whether a folder could be created or written at ``path`` (its nearest existing ancestor is
    writable)."""
    path = os.path.abspath(path)
    while not os.path.exists(path):
        parent = os.path.dirname(path)
        if parent == path:
            return False
        path = parent
    return os.path.isdir(path) and os.access(path, os.W_OK | os.X_OK)


def _installed(package_dir) -> bool:
    """Whether ``package_dir`` lies in an installation's ``site-packages`` (``pip install .``, not editable) rather
    than in a source tree (a clone, an editable install)."""
    return any(part in ("site-packages", "dist-packages") for part in Path(os.path.abspath(package_dir)).parts)


def _cache_fallback() -> str | None:
    """A per-user temporary folder for numba's cache where it has nowhere else to write one (a read-only
    install run by a user without a home folder: numba's ``cache=True`` kernels would fail to compile with
    "no locator available"); None where a source tree's ``__pycache__`` or the user cache can be written."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return None
    here = os.path.dirname(os.path.abspath(__file__))
    xdg = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    in_tree = not _installed(here) and _can_write_under(os.path.join(here, "__pycache__"))
    if in_tree or _can_write_under(os.path.join(xdg, "numba")):
        return None
    import tempfile

    uid = os.getuid() if hasattr(os, "getuid") else None
    path = os.path.join(tempfile.gettempdir(), f"cmax-numba-cache-{uid if uid is not None else 'user'}")
    try:  # the user's own, private folder; one made by somebody else (numba loads pickles from it) is not used
        os.makedirs(path, mode=0o700, exist_ok=True)
        st = os.stat(path)
    except OSError:
        return None
    if uid is not None and (st.st_uid != uid or st.st_mode & 0o077):
        return None
    return path


if (_fallback := _cache_fallback()) is not None:
    os.environ["NUMBA_CACHE_DIR"] = _fallback

import numba  # noqa: E402
import numpy as np  # noqa: E402

if "NUMBA_THREADING_LAYER" in os.environ:
    numba.config.THREADING_LAYER = os.environ["NUMBA_THREADING_LAYER"]

#: The project's top-level packages; their folders lie side by side (in the checkout or in ``site-packages``).
_PACKAGES = ("cmax", "eval", "learned", "scripts")
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _keep_caches_out_of_the_installation() -> bool:
    """In an installed copy, have numba cache this project's kernels in its user-wide cache folder, not beside the
    modules (numba's first choice wherever it can write there); after ``NUMBA_CACHE_DIR``, which is still obeyed.
    Returns whether the locator was added (not for a source tree, nor a numba without the classes it extends)."""
    if not _installed(_ROOT):
        return False
    try:
        from numba.core import caching

        impl = getattr(caching, "CacheImpl", None) or caching._CacheImpl
        user_wide = getattr(caching, "UserWideCacheLocator", None) or caching._UserWideCacheLocator
        locators = impl._locator_classes
    except (ImportError, AttributeError):  # another numba: its own choice (in-tree where writable)
        return False
    if any(getattr(c, "cmax_installed", False) for c in locators):
        return True
    own = tuple(os.path.join(_ROOT, p) + os.sep for p in _PACKAGES)

    class InstalledPackageCacheLocator(user_wide):
        """numba's user-wide cache locator, for this installed project's files only."""

        cmax_installed = True

        @classmethod
        def from_function(cls, py_func, py_file):
            if not os.path.abspath(py_file).startswith(own):
                return None
            return super().from_function(py_func, py_file)

    first = 1 if locators and "UserProvided" in locators[0].__name__ else 0
    locators.insert(first, InstalledPackageCacheLocator)
    return True


_USER_WIDE_WHEN_INSTALLED = _keep_caches_out_of_the_installation()

__all__ = ["check_num_threads", "drop_stale_caches"]

_STAMP = ".numba-deps"
_CACHED_KERNEL = re.compile(rb"jit\([^)]*\bcache\s*=\s*True")


def _imported_modules(source: str, package: str) -> set[str]:
    """Names of the sibling modules that ``source`` imports (``from .m import``, ``from . import m``, and the
    same spelled with ``package``)."""
    pkg = re.escape(package)
    names = set(re.findall(rf"^\s*from\s+(?:\.|{pkg}\.)(\w+)\s+import\b", source, re.M))
    for group in re.findall(rf"^\s*from\s+(?:\.|{pkg})\s+import\s+\(?([\w\s,]+)", source, re.M):
        names.update(n.split()[0] for n in group.split(",") if n.strip())
    return names


def _cache_dirs(package_dir: Path) -> list[Path]:
    """Where numba may keep the package's cache files: its ``__pycache__`` (not for an installed copy),
    ``NUMBA_CACHE_DIR`` and the user-wide cache (the last two under numba's per-directory subfolder name)."""
    dirs = [] if _USER_WIDE_WHEN_INSTALLED and _installed(package_dir) else [package_dir / "__pycache__"]
    path = os.path.abspath(package_dir)  # as numba names the folder: its name and the sha1 of its path
    sub = os.path.basename(path) + "_" + hashlib.sha1(path.encode()).hexdigest()
    if numba.config.CACHE_DIR:
        dirs.append(Path(numba.config.CACHE_DIR) / sub)
    try:
        from numba.misc.appdirs import AppDirs

        dirs.append(Path(AppDirs(appname="numba", appauthor=False).user_cache_dir) / sub)
    except Exception:  # noqa: BLE001  (an older or newer numba without it: the in-tree cache is still checked)
        pass
    return dirs


def drop_stale_caches(package_dir, package: str) -> list[str]:
    """Delete the numba cache files of every module of ``package_dir`` (a package named ``package``) whose
    source, or that of a module of the package it imports directly or through others, changed since the
    files were written (or that has cache files of unknown provenance); returns the deleted file names.

    A module counts when it has a ``...jit(..., cache=True)`` kernel. Its fingerprint (sha256 over the sources of it and
    its imported modules) is stored as ``<module>.numba-deps`` beside the cache files. Never raises for an
    unreadable or read-only place: the check is skipped there.
    """
    root = Path(package_dir)
    try:
        sources = {p.stem: p.read_bytes() for p in sorted(root.glob("*.py"))}
    except OSError:
        return []
    deps = {m: _imported_modules(src.decode("utf-8", "replace"), package) & sources.keys()
            for m, src in sources.items()}
    deleted: list[str] = []
    caches = _cache_dirs(root)
    for module, src in sources.items():
        if not _CACHED_KERNEL.search(src):
            continue
        closure, todo = {module}, [module]
        while todo:
            for d in deps[todo.pop()] - closure:
                closure.add(d)
                todo.append(d)
        digest = hashlib.sha256()
        for m in sorted(closure):
            digest.update(m.encode() + b"\0" + hashlib.sha256(sources[m]).digest())
        fingerprint = digest.hexdigest()
        for cache in caches:
            stamp = cache / (module + _STAMP)
            try:
                if cache == root / "__pycache__":  # the in-tree cache, which numba creates at the first import anyway
                    cache.mkdir(exist_ok=True)
                if not cache.is_dir() or (stamp.is_file() and stamp.read_text().strip() == fingerprint):
                    continue
                for f in sorted(cache.glob(module + ".*.nb[ic]")):
                    f.unlink(missing_ok=True)
                    deleted.append(f.name)
                tmp = cache / f".{module}{_STAMP}.{os.getpid()}.tmp"
                tmp.write_text(fingerprint + "\n")
                os.replace(tmp, stamp)
            except OSError:
                continue
    return deleted


drop_stale_caches(os.path.dirname(os.path.abspath(__file__)), "cmax")


def check_num_threads(num_threads: int) -> int:
    """Validate a thread count argument (1 .. the number of numba threads available)."""
    if isinstance(num_threads, bool) or not isinstance(num_threads, (int, np.integer)) or num_threads < 1:
        raise ValueError(f"num_threads must be an integer >= 1, got {num_threads!r}")
    n = int(num_threads)
    return min(n, numba.config.NUMBA_NUM_THREADS)
