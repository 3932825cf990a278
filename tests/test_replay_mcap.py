"""`kambara replay --mcap`: a recording of the drivers' samples replays through the same
estimator to the same states as the captures they came from."""
import csv

import numpy as np

from conftest import FIXTURES
from gateway.services.recorder import McapRecorder
from tools.replay import Replay, replay_files, replay_mcap
from tools.captures import read_can_log, read_serial_log
from gateway.cli import main


def _record_fixture_samples(cfg, fixture, out_dir):
    """Decode a fixture with the drivers' decoders and record each sample as the bus would."""
    rep = Replay(cfg)
    samples = []
    rep.est.push_many = samples.extend  # capture what the decoders hand on, in order
    events = [("can", m.timestamp, m) for m in read_can_log(fixture / "can.log")]
    events += [("tcm2", t, None, text) for t, text in read_serial_log(fixture / "tcm2.log")]
    events.sort(key=lambda e: e[1])
    rep.run_events(events)
    rec = McapRecorder(out_dir, cfg.recorder).start()
    for s in samples:
        assert rec.offer(f"{cfg.zenoh.prefix}/{type(s).KEY}", type(s).encoding(), s.to_bytes())
    rec.close(timeout_s=10.0)
    return len(samples)


def test_mcap_replay_matches_capture_replay(cfg, tmp_path):
    fixture = FIXTURES / "survey_15s"
    n = _record_fixture_samples(cfg, fixture, tmp_path / "rec")
    s_files = replay_files(cfg, fixture / "can.log", fixture / "tcm2.log", tmp_path / "a.csv", progress=False)
    s_mcap = replay_mcap(cfg, tmp_path / "rec", tmp_path / "b.csv")
    assert sum(v for k, v in s_mcap["samples"].items() if k != "undecodable") == n
    assert s_mcap["rows_written"] == s_files["rows_written"] > 1000
    a = np.loadtxt(tmp_path / "a.csv", delimiter=",", skiprows=1)
    b = np.loadtxt(tmp_path / "b.csv", delimiter=",", skiprows=1)
    # Same samples, same order, same filter: the same states (to the CSV's printed digits).
    assert np.allclose(a, b, atol=1e-5)


def test_mcap_replay_cli_and_usage_errors(cfg, tmp_path, capsys):
    fixture = FIXTURES / "survey_15s"
    _record_fixture_samples(cfg, fixture, tmp_path / "rec")
    assert main(["replay", "--mcap", str(tmp_path / "rec"), "--out", str(tmp_path / "s.csv")]) == 0
    with open(tmp_path / "s.csv") as f:
        assert next(csv.reader(f))[:4] == ["t", "x", "y", "z"]
    assert main(["replay", "--out", str(tmp_path / "x.csv")]) == 2
    assert main(["replay", "--mcap", str(tmp_path / "rec"), "--can", str(fixture / "can.log"),
                 "--out", str(tmp_path / "x.csv")]) == 2
    assert main(["replay", "--mcap", str(tmp_path / "missing"), "--out", str(tmp_path / "x.csv")]) == 1
    assert "recording not found" in capsys.readouterr().err
