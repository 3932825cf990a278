"""A full disk under the recorder, for real: a 256 kB tmpfs in a private mount namespace
(root and unshare needed, else skipped). One event, no crash loop, no empty file, and
recording on into a new file once space is freed."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("unshare") is None, reason="needs root and unshare -m")
def test_a_full_disk_is_one_event_and_recording_resumes(tmp_path):
    d = tmp_path / "rec"
    d.mkdir()
    script = f"mount -t tmpfs -o size=256k tmpfs {d} && exec {sys.executable} {TESTS / 'recorder_full_disk.py'} {d}"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS.parent), os.environ.get("PYTHONPATH", "")]))
    p = subprocess.run(["unshare", "-m", "sh", "-c", script], capture_output=True, text=True, timeout=60, env=env)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout.splitlines()[-1])
    texts = [t for _, t, _ in r["events"]]
    assert texts == ["recording stopped: no space left on tmpfs", "recording resumed"], texts
    assert r["events"][0][0] == 2 and r["alive"] and r["stats"]["disk_full"] == 1
    assert r["stats"]["dropped_no_space"] >= 400                  # counted while full
    assert all(n > 0 for _, n in r["files"].values())             # no file without a message
    assert len(r["files"]) == len(r["files_when_full"])          # one freed, one new after
    assert set(r["files"]) - set(r["files_when_full"])            # the new one
    written = sum(n for _, n in r["files"].values())
    assert written >= 50 and r["stats"]["written"] >= written     # the 50 offered after it resumed, at least
