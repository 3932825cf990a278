"""numba's on-disk cache of the compiled kernels, keyed by every kernel source file.

numba caches a compiled function next to its module (``__pycache__``) and checks only that
module's own file for changes. A kernel that inlines another module's functions (the sample
loop inlines ekf/conversion.py and ekf/kernels.py) would keep the old machine code when only
the other file changed: on a developer's tree, or on a vehicle after an update. So the cache
lives in a directory named by a hash of all the kernel sources, ``__pycache__/numba-<hash>``
at the repository root (``~/.cache/kambara/`` when that is not writable): any change to any
of them starts a fresh cache, and older ones there are removed. A NUMBA_CACHE_DIR set in the
environment is left as it is (then unkeyed). Every kernel module imports this before it
defines a kernel.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from pathlib import Path

import numba

ROOT = Path(__file__).resolve().parents[1]
KERNEL_SOURCES = ("drivers/can_kernel.py", "drivers/capture_kernel.py", "ekf/kernels.py",
                  "ekf/conversion.py", "ekf/sample_loop.py", "tools/replay.py")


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


def cache_dir(root: Path = ROOT) -> Path:
    """The keyed cache directory for the sources under ``root`` (created), others pruned."""
    name = f"numba-{source_key(root)}"
    for base in (root / "__pycache__", Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "kambara"):
        if _writable(base / name):
            for old in base.glob("numba-*"):
                if old.name != name:
                    shutil.rmtree(old, ignore_errors=True)   # a process still on it recompiles in memory
            return base / name
    raise OSError(f"no writable directory for numba's cache under {root} or the user cache")


if not os.environ.get("NUMBA_CACHE_DIR"):
    numba.config.CACHE_DIR = str(cache_dir())
