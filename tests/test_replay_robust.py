"""Corrupt capture lines are counted and skipped, not fatal (``--strict``: the first stops the
replay, named): a cut line, a NaN stamp, bad hex, a frame far in the future, a non-ASCII
byte named on its own line."""
from __future__ import annotations

import json

import numpy as np

from gateway.cli import main
from tests.conftest import FIXTURES

SRC = FIXTURES / "survey_15s"


def _corrupt(tmp_path):
    can = SRC.joinpath("can.log").read_bytes().splitlines(keepends=True)
    tcm = SRC.joinpath("tcm2.log").read_bytes().splitlines(keepends=True)
    future = can[3000].replace(can[3000][1:can[3000].index(b")")], b"1000000000000.000000")
    can[1000:1000] = [b"(1700000003.1) can0 18\n"]                        # cut by a power loss
    can[2000:2000] = [b"(nan) can0 181#540036007D000004\n"]                # a NaN stamp
    can[2500:2500] = [b"(1700000006.000000) can0 181#54Z036007D000004\n"]  # bad hex
    can[3003] = future                                                    # one frame at t = 1e12
    tcm[79] = tcm[79].replace(b"P", b"\xe9", 1)                           # a non-ASCII byte, line 80
    (tmp_path / "can.log").write_bytes(b"".join(can))
    (tmp_path / "tcm2.log").write_bytes(b"".join(tcm))
    return tmp_path / "can.log", tmp_path / "tcm2.log"


def _replay(can, tcm, out, *extra):
    return main(["replay", "--can", str(can), "--tcm2", str(tcm), "--out", str(out), "--no-progress",
                 "--summary", str(out.with_suffix(".json")), *extra])


def test_corrupt_lines_are_counted_and_skipped(tmp_path, capsys):
    assert _replay(SRC / "can.log", SRC / "tcm2.log", tmp_path / "clean.csv") == 0
    can, tcm = _corrupt(tmp_path)
    assert _replay(can, tcm, tmp_path / "bad.csv") == 0
    out = capsys.readouterr().out
    s = json.loads((tmp_path / "bad.json").read_text())
    assert s["skipped_lines"] == {"malformed": 3, "time_jump": 1, "not_ascii": 1}
    assert "tcm2.log:80: not ASCII" in out and "can.log:1001: not a candump" in out
    clean = np.loadtxt(tmp_path / "clean.csv", delimiter=",", skiprows=1)
    bad = np.loadtxt(tmp_path / "bad.csv", delimiter=",", skiprows=1)
    # one conversion lost with its frame (the one at 1e12), none to the reorder horizon
    assert len(clean) - 2 <= len(bad) <= len(clean)
    assert s["estimator"]["resets"] == 0 and s["estimator"]["late_dropped"] == 0
    assert np.abs(bad[-1, 1:4] - clean[-1, 1:4]).max() < 0.05


def test_strict_stops_at_the_first_bad_line_and_names_it(tmp_path, capsys):
    can, tcm = _corrupt(tmp_path)
    assert _replay(SRC / "can.log", tcm, tmp_path / "s.csv", "--strict") == 1
    assert "tcm2.log:80: not ASCII text" in capsys.readouterr().err   # the serial capture's, named right
    assert _replay(can, tcm, tmp_path / "s.csv", "--strict") == 1     # the first in receive time
    assert "can.log:1001: not a candump" in capsys.readouterr().err
    # a far-future frame alone: strict stops at it too, rather than losing every row after it
    lines = SRC.joinpath("can.log").read_bytes().splitlines(keepends=True)
    lines[3000] = lines[3000].replace(lines[3000][1:lines[3000].index(b")")], b"1000000000000.000000")
    (tmp_path / "future.log").write_bytes(b"".join(lines))
    assert _replay(tmp_path / "future.log", SRC / "tcm2.log", tmp_path / "s.csv", "--strict") == 1
    assert "future.log:3001: a receive time" in capsys.readouterr().err
