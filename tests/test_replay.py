"""``kambara replay``: the CSV contract, bad captures, corrupt lines counted, and the BROAD
real-data trials (a slice, to stay fast) against the anchors."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import FIXTURES
from ekf.estimator import STATE_COLUMNS
from gateway.cli import main
from tools.captures import write_can_log, write_serial_log
from tools.faults import Fault
from tools.sim.run import simulate

HEADER = ("t,x,y,z,qw,qx,qy,qz,roll_deg,pitch_deg,yaw_deg,u,v,w,p,q,r,temp_c,"
          "sd_x,sd_y,sd_z,sd_roll_deg,sd_pitch_deg,sd_yaw_deg,sd_u,sd_v,sd_w")
REPO = Path(__file__).resolve().parents[1]
BROAD = REPO.parent / "shared" / "data" / "broad"


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    d = tmp_path_factory.mktemp("caps")
    faults = [Fault("serial_corrupt", 8.0, 6.0, {"p_corrupt": 0.3, "p_truncate": 0.1}),
              Fault("can_drop", 12.0, 3.0, {"p": 0.05})]
    out = simulate("survey", seed=7, duration_s=20.0, faults=faults)
    write_can_log(d / "can.log", out.can_messages())
    write_serial_log(d / "tcm2.log", out.tcm2_lines())
    return d, out


def test_replay_writes_the_state_csv(captures, capsys):
    d, out = captures
    rc = main(["replay", "--can", str(d / "can.log"), "--tcm2", str(d / "tcm2.log"), "--out", str(d / "state.csv"),
               "--summary", str(d / "summary.json"), "--no-progress"])
    assert rc == 0
    text = (d / "state.csv").read_text().splitlines()
    assert text[0] == HEADER == ",".join(STATE_COLUMNS)
    s = json.loads((d / "summary.json").read_text())
    # one row per MotionPak conversion the decoder produced
    assert len(text) - 1 == s["rows_written"] == s["samples"]["MotionPakSample"]
    a = np.loadtxt(d / "state.csv", delimiter=",", skiprows=1)
    assert a.shape[1] == 27 and np.isfinite(a).all()
    assert np.all(np.diff(a[:, 0]) > 0)
    assert abs(a[0, 1]) < 0.01 and abs(a[0, 2]) < 0.01     # x, y start at the start position
    # corrupt lines still replay, and what the faults did is in the summary
    inj = out.counts
    assert s["tcm2"]["rejected_words"] == inj["tcm2"]["lines_corrupted"] + inj["tcm2"]["lines_truncated"]
    assert s["can"]["lost_conversions"] == inj["adc"]["conversions_fully_lost"]
    printed = capsys.readouterr().out
    assert "rows" in printed and "lost conversions" in printed and "gated" in printed


def test_missing_capture_is_a_clear_error(tmp_path, capsys):
    rc = main(["replay", "--can", str(tmp_path / "nope.log"), "--tcm2", str(tmp_path / "t.log"),
               "--out", str(tmp_path / "s.csv"), "--no-progress"])
    assert rc == 1
    assert "nope.log" in capsys.readouterr().err


def test_bad_line_names_file_and_line(captures, tmp_path, capsys):
    d, _ = captures
    lines = (d / "can.log").read_text().splitlines()
    lines[41] = "(garbage line"
    bad = tmp_path / "bad.log"
    bad.write_text("\n".join(lines) + "\n")
    rc = main(["replay", "--can", str(bad), "--tcm2", str(d / "tcm2.log"), "--out", str(tmp_path / "s.csv"),
               "--no-progress", "--strict"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "bad.log" in err and "42" in err
    # without --strict: counted, named, skipped
    rc = main(["replay", "--can", str(bad), "--tcm2", str(d / "tcm2.log"), "--out", str(tmp_path / "s.csv"),
               "--no-progress"])
    out = capsys.readouterr().out
    assert rc == 0 and "skipped lines {'malformed': 1}" in out and "bad.log:42: not a candump" in out


@pytest.mark.skipif(not BROAD.is_dir(), reason="../shared/data/broad not present")
@pytest.mark.parametrize("prefix", ["01", "05", "11", "14", "32", "36"])
def test_broad_trial_beats_every_anchor_with_one_configuration(prefix, tmp_path):
    """Every shared BROAD trial (continuous rotation, rests, translation, a magnet fixed to
    the IMU) with fixtures/broad-rig.toml alone: the total error beats every anchor's, and the
    heading beats the gyro with its rest bias removed and every AHRS that fuses a
    magnetometer (bench/score_broad.py prints the table)."""
    sys.path.insert(0, str(REPO / "bench"))
    from score_broad import MAG_AHRS, replay_trial, trials
    trial = next(t for t in trials() if t.name.startswith(prefix))
    sc, summary = replay_trial(trial, out_dir=tmp_path)
    anchors = json.loads((trial / "anchors.json").read_text())
    best = min(v["total_rmse_deg"] for v in anchors.values())
    heading = min([anchors["gyro_restbias"]["heading_rmse_deg"]]
                  + [v["heading_rmse_deg"] for k, v in anchors.items() if k in MAG_AHRS])
    assert sc["samples"] > 5000
    assert sc["total_rmse_deg"] < best, (sc, best)
    assert sc["heading_rmse_deg"] < heading, (sc, heading)
    assert summary["estimator"]["resets"] == 0


def test_a_bad_line_stops_the_replay_after_the_rows_before_it(tmp_path, capsys):
    """A CAN log cut off mid-line (a power loss), or with a line that is not candump's: the
    replay stops with the file and line named, and state.csv keeps every conversion before
    that line (the reader yields the frames before it, also inside one big chunk)."""
    src = FIXTURES / "faults_20s"
    text = (src / "can.log").read_text().splitlines()
    bad = tmp_path / "can.log"
    bad.write_text("\n".join(text[:5000]) + "\n(1700000012.3) can0 18")   # no newline: the cut
    out = tmp_path / "state.csv"
    rc = main(["replay", "--can", str(bad), "--tcm2", str(src / "tcm2.log"), "--out", str(out), "--no-progress",
               "--strict"])
    err = capsys.readouterr().err
    assert rc == 1 and "can.log:5001: not a candump" in err and "holds the rows before it" in err
    t_last_frame = float(text[4999].split(")")[0][1:])
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    # every conversion but the reorder window's last 0.1 s (not flushed on an error)
    assert t_last_frame - 0.15 < rows[-1, 0] <= t_last_frame and len(rows) > 1000


def test_a_bad_serial_line_stops_the_replay_at_the_last_good_one(tmp_path, capsys):
    """A serial capture line that is not the format's: the replay runs both captures up to the
    last good serial line (no CAN frame after it, the TCM2 would look lost), then stops with
    the file and line named."""
    src = FIXTURES / "faults_20s"
    lines = (src / "tcm2.log").read_text().splitlines()
    bad = tmp_path / "tcm2.log"
    bad.write_text("\n".join(lines[:99] + ["garbage"] + lines[99:]) + "\n")
    out = tmp_path / "state.csv"
    rc = main(["replay", "--can", str(src / "can.log"), "--tcm2", str(bad), "--out", str(out), "--no-progress",
               "--strict"])
    err = capsys.readouterr().err
    assert rc == 1 and "tcm2.log:100: not a serial capture line" in err
    t_last_good = float(lines[98].split(")")[0][1:])
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    assert t_last_good - 0.15 < rows[-1, 0] <= t_last_good and len(rows) > 500
