"""Bad input to the commands ends in one line and the README's exit code, not a traceback:
a configuration that is not UTF-8, a truth line beyond the CSV reader's limit, a non-finite
number on the command line, a MAVLink endpoint the bridge could never open."""
from __future__ import annotations

import logging

import pytest

from gateway.cli import main
from gateway.contract.config import load_config
from tests.conftest import FIXTURES, free_port
from tools.captures import CaptureError, TRUTH_COLUMNS, read_truth

CAN = FIXTURES / "survey_15s" / "can.log"


def _one_line(err: str) -> bool:
    return "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_a_config_that_is_not_utf8_is_a_configuration_error(tmp_path, capsys):
    bad = tmp_path / "v.toml"
    bad.write_bytes(b'extends = "kambara"\n[vehicle]\nname = "k\xe9"\n')
    assert main(["replay", "--config", str(bad), "--can", str(CAN), "--out", str(tmp_path / "s.csv")]) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and "not UTF-8 text (byte 0xe9" in err


def test_a_huge_truth_line_is_named(tmp_path, capsys):
    truth = tmp_path / "truth.csv"
    truth.write_text(",".join(TRUTH_COLUMNS) + "\n" + "1" * (10 << 20) + "\n")
    with pytest.raises(CaptureError, match="truth.csv:2: not a CSV line"):
        read_truth(truth)
    poses = tmp_path / "poses.csv"
    poses.write_text("t,x,y,z,roll_deg,pitch_deg,yaw_deg\n" + "1" * (10 << 20) + "\n")
    assert main(["calibrate", "--truth", str(poses), "--can", str(CAN), "--out", str(tmp_path / "cal")]) == 2
    err = capsys.readouterr().err
    assert _one_line(err) and "poses.csv:2: not a CSV line" in err


@pytest.mark.parametrize("argv", [["sim", "--scenario", "survey", "--duration", "nan", "--out", "x"],
                                  ["record", "--out", "x", "--duration=-inf"],
                                  ["calibrate", "--truth", "t", "--can", "c", "--out", "o", "--lag", "nan"]])
def test_a_non_finite_number_on_the_command_line_is_bad_usage(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and "argument --" in err and ("finite" in err or "--lag" in err)


def test_a_bad_mavlink_endpoint_is_refused_at_start(capsys):
    # its own Zenoh port, so that a regression (the service starting anyway) binds nothing fixed
    rc = main(["run", "--sim", "--duration", "1", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}",
               "--mavlink", "udpout:nonsense"])
    err = capsys.readouterr().err
    assert rc == 2 and "mavlink.endpoints: 'udpout:nonsense': expected udpout:HOST:PORT" in err


def test_run_warns_when_signing_is_off_beyond_loopback(caplog):
    from gateway.services.service import check_mavlink_endpoints
    cfg = load_config()
    caplog.set_level(logging.WARNING, "gateway.services.service")
    check_mavlink_endpoints(cfg)                        # udpout:127.0.0.1:14550: no warning
    assert not caplog.records
    mav = cfg.mavlink.__class__(**{**cfg.mavlink.__dict__, "endpoints": ("udpin:0.0.0.0:14550",)})
    check_mavlink_endpoints(cfg.replace(mavlink=mav))
    (rec,) = caplog.records
    assert "signing is off" in rec.getMessage() and "udpin:0.0.0.0:14550" in rec.getMessage()
    caplog.clear()
    mav = cfg.mavlink.__class__(**{**mav.__dict__, "signing_key_file": "/etc/kambara/mavlink.key"})
    check_mavlink_endpoints(cfg.replace(mavlink=mav))
    assert not caplog.records
