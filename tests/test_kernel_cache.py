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


def _blas_calls(path: Path) -> list[str]:
    """The numpy calls in a source that numba lowers through BLAS (np.dot, np.linalg, @, ...)."""
    import ast
    blas = {"dot", "vdot", "inner", "matmul", "linalg", "cov", "corrcoef", "correlate", "convolve"}
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.MatMult):
            found.append(f"{path.name}:{node.lineno} @")
        elif isinstance(node, ast.Attribute) and node.attr in blas and isinstance(node.value, ast.Name) \
                and node.value.id in ("np", "numpy"):
            found.append(f"{path.name}:{node.lineno} np.{node.attr}")
        elif isinstance(node, ast.Attribute) and node.attr == "dot":     # an array's own a.dot(b)
            found.append(f"{path.name}:{node.lineno} .dot")
    return found


def test_no_kernel_calls_blas(tmp_path):
    """load_registries hides scipy.linalg from numba's BLAS probe: right only while no kernel
    needs BLAS (a kernel that did would take numba's plain loop instead in that process)."""
    probe = tmp_path / "probe.py"
    probe.write_text("import numpy as np\nc = a @ b\nd = np.dot(a, b) + np.linalg.norm(a)\ne = a.dot(b)\n")
    assert sorted(_blas_calls(probe)) == ["probe.py:2 @", "probe.py:3 np.dot", "probe.py:3 np.linalg", "probe.py:4 .dot"]
    for rel in kc.KERNEL_SOURCES + ("tools/replay.py",):
        assert _blas_calls(kc.ROOT / rel) == [], rel


def test_a_replay_imports_neither_scipy_linalg_nor_scipy_special(tmp_path):
    """Start-up: numba's registries load without scipy.linalg (load_registries) and the gate's
    chi-square quantiles come from ekf/filter.py's table, so a replay never pays for either."""
    import subprocess
    import sys
    fx = kc.ROOT / "fixtures" / "survey_15s"
    code = ("import sys, logging; logging.disable(logging.WARNING)\n"
            "from gateway.contract.config import load_config\n"
            "from tools.replay import replay_files\n"
            f"s = replay_files(load_config(), {str(fx / 'can.log')!r}, {str(fx / 'tcm2.log')!r}, "
            f"{str(tmp_path / 'state.csv')!r}, progress=False)\n"
            "import numba.np.arraymath as a\n"
            "print(s['rows_written'], a._HAVE_BLAS, sorted(m for m in sys.modules if m.startswith(('scipy.linalg', 'scipy.special'))))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=kc.ROOT, capture_output=True, text=True, check=True).stdout
    rows, have_blas, scipy_mods = out.split(" ", 2)
    assert int(rows) > 1000 and have_blas == "False" and scipy_mods.strip() == "[]"
