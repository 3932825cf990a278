"""numba's on-disk cache of the compiled kernels, keyed by the kernel sources.

numba caches a compiled function next to its module (``__pycache__``) and checks only that
module's own file for changes. A kernel that inlines another module's functions (the sample
loop inlines ekf/conversion.py and the ekf/kernels/ modules) would keep the old machine code when only
the other file changed: on a developer's tree, or on a vehicle after an update. So the cache
lives in a directory named by a hash of those sources, ``<base>/numba-<hash>``: any change
to any of them starts a fresh cache, and the older ones in that base are removed.

The base is NUMBA_CACHE_DIR when the environment sets one (the vehicle's service unit:
/var/lib/kambara/numba-cache), else ``__pycache__`` at the repository root, else (not
writable) a directory of this tree's own under ``~/.cache/kambara``, so that one tree's
pruning never removes another's cache. Every kernel module imports this before it defines a
kernel (tools/replay.py's CSV kernel calls nothing outside its file, so numba's own check
covers it and its source is not in the key).

numba's lowering registries load at the first kernel (compiled or from the cache); one of them,
numba.np.arraymath, imports scipy.linalg only to ask whether np.dot may call BLAS (a quarter of a
second, a fifth of a replay's start-up). No kernel here calls BLAS (test_kernel_cache.py checks
the sources), so :func:`load_registries` loads them with scipy out of sight: numba then takes
the plain loops for the dot products it writes itself (np.cov, np.correlate; none used here).
scipy.linalg stays importable after that; a process that has imported it already is not
touched.
"""
from __future__ import annotations

import hashlib
import importlib.abc
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numba

ROOT = Path(__file__).resolve().parents[2]
KERNEL_SOURCES = ("drivers/can_kernel.py", "drivers/capture_kernel.py", "ekf/kernels/layout.py",
                  "ekf/kernels/quaternion.py", "ekf/kernels/models.py", "ekf/kernels/sparse.py",
                  "ekf/kernels/propagation.py", "ekf/kernels/updates.py", "ekf/kernels/censored_depth.py",
                  "ekf/kernels/outputs.py", "ekf/kernels/model_step.py", "ekf/conversion.py",
                  "ekf/sample_loop.py")


def source_key(root: Path = ROOT) -> str:
    """A hash of the kernel sources under ``root``, 16 hex digits."""
    h = hashlib.sha256()
    for rel in KERNEL_SOURCES:
        h.update(rel.encode() + b"\0" + (root / rel).read_bytes())
    return h.hexdigest()[:16]


def _writable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=path).close()
        return True
    except OSError:
        return False


def _bases(root: Path, environ) -> list[Path]:
    if environ.get("NUMBA_CACHE_DIR"):
        return [Path(environ["NUMBA_CACHE_DIR"])]
    user = Path(environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "kambara"
    return [root / "__pycache__", user / hashlib.sha256(str(root).encode()).hexdigest()[:16]]


def cache_dir(root: Path = ROOT, environ=os.environ) -> Path:
    """The keyed cache directory for the sources under ``root`` (created); the other keys'
    directories in the same base removed."""
    name = f"numba-{source_key(root)}"
    for base in _bases(root, environ):
        if _writable(base / name):
            for old in base.glob("numba-*"):
                if old.name != name:
                    shutil.rmtree(old, ignore_errors=True)
            return base / name
    raise OSError(f"no writable directory for numba's cache: {', '.join(map(str, _bases(root, environ)))}")


class _NoScipy(importlib.abc.MetaPathFinder):
    """Refuses scipy.linalg's import, so that numba's BLAS probe answers "no BLAS"."""

    def find_spec(self, name, path=None, target=None):
        if name == "scipy.linalg" or name.startswith("scipy.linalg."):
            raise ImportError(f"{name}: not while numba loads its registries (gateway/contract/kernel_cache.py)")
        return None


def load_registries() -> None:
    """numba's target registries, loaded now without importing scipy (module docstring)."""
    from numba.core.registry import cpu_target
    if "scipy.linalg" in sys.modules:
        cpu_target.target_context.refresh()
        return
    finder = _NoScipy()
    sys.meta_path.insert(0, finder)
    try:
        cpu_target.target_context.refresh()
    finally:
        sys.meta_path.remove(finder)


numba.config.CACHE_DIR = str(cache_dir())
load_registries()
