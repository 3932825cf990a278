"""gateway/contract/kernel_cache.py: numba's cache directory is keyed by the kernel sources, so a
change to a module that another kernel inlines (ekf/conversion.py into the sample loop) can
never leave stale machine code behind (numba itself checks only a function's own file)."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numba
import pytest

from gateway.contract import kernel_cache as kc


def _tree(tmp_path: Path) -> Path:
    for rel in kc.KERNEL_SOURCES:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(kc.ROOT / rel, tmp_path / rel)
    return tmp_path


def test_any_kernel_source_changes_the_cache_directory(tmp_path):
    root = _tree(tmp_path)
    first = kc.cache_dir(root, environ={})
    assert first.is_dir() and first.parent == root / "__pycache__"
    assert kc.cache_dir(root, environ={}) == first                   # same sources, same cache
    for rel in ("ekf/conversion.py", "drivers/can_kernel.py"):
        with open(root / rel, "a") as f:
            f.write("\n# an edit\n")
        new = kc.cache_dir(root, environ={})
        assert new != first and new.is_dir()
        assert not first.exists()                                    # the old one pruned
        first = new


def test_a_numba_cache_dir_from_the_environment_is_the_base_and_still_keyed(tmp_path):
    """The vehicle's service unit sets NUMBA_CACHE_DIR: the keyed directory goes inside it."""
    root = _tree(tmp_path / "tree")
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")}
    d = kc.cache_dir(root, environ=env)
    assert d == tmp_path / "numba-cache" / f"numba-{kc.source_key(root)}" and d.is_dir()


def test_this_process_caches_the_kernels_in_the_keyed_directory():
    base = Path(os.environ["NUMBA_CACHE_DIR"]) if os.environ.get("NUMBA_CACHE_DIR") else kc.ROOT / "__pycache__"
    assert numba.config.CACHE_DIR == str(base / f"numba-{kc.source_key()}")
    from ekf.kernels.censored_depth import log_ndtr
    assert log_ndtr(0.0) == pytest.approx(-0.6931471805599453)
    assert any(Path(numba.config.CACHE_DIR).rglob("censored_depth.log_ndtr-*.nbi"))
