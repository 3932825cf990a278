"""Captures through the real runners: CAN frames played onto a python-can virtual bus (capture
timestamps preserved), TCM2 lines written into a pseudo-terminal by the TCM2 emulator (which
also answers the driver's start-up sequence); samples collected from Zenoh.

- A zero-error simulation (tools.sim with Perturbation.none() and the noise switched off):
  decoded values equal the truth to the ICD's resolution.
- survey_faults (the default error model): every counter equals what the fault injector
  says reached the bus (faults.json "counts").
- the simulator's fixtures/*/ (can.log, tcm2.log, faults.json) when present: the same counts.
- ../shared/data/broad: conversions, clipped conversions and tilt-out-of-range words equal
  meta.json (pure decoders: every frame of the two trials).
"""
from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
import uuid

import can
import numpy as np
import pytest

from conftest import FIXTURES, SHARED
from gateway.contract import icd
from drivers.can_decoder import CanDecoder
from drivers.runner import run_can, run_tcm2
from drivers.tcm2 import Tcm2Parser
from ekf.quat import euler_from_quat, quat_to_rot
from gateway.contract.bus import Bus
from gateway.contract.schema import DepthSample, DriverHealth, MotionPakSample, Tcm2Sample, ThrustSample
from tools import captures
from tools.emulators.tcm2_device import Tcm2Device

BROAD = SHARED / "data" / "broad"
SPEEDUP_TCM2 = 10.0      # lines replayed 10x faster than captured ...
FAST_BAUD = 115200       # ... on a faster line (the driver stamps by arrival; compared by order)


def zero_error_cfg(cfg):
    mp = dataclasses.replace(
        cfg.sensors.motionpak, gyro_noise_density_rad_s_sqrt_hz=0.0, gyro_bias_instability_rad_s=0.0,
        gyro_bias_random_walk_rad_s2_sqrt_hz=0.0, accel_noise_density_m_s2_sqrt_hz=0.0,
        accel_bias_instability_m_s2=0.0, accel_bias_random_walk_m_s3_sqrt_hz=0.0, temperature_noise_c=0.0)
    return cfg.replace(sensors=dataclasses.replace(
        cfg.sensors, motionpak=mp, depth=dataclasses.replace(cfg.sensors.depth, noise_m=0.0),
        tcm2=dataclasses.replace(cfg.sensors.tcm2, heading_noise_deg=0.0, tilt_noise_deg=0.0, field_noise_ut=0.0)))


def play(cfg, can_msgs, tcm2_lines, timeout_s=60.0):
    """Run both drivers on the captures; returns (samples by kind, final health by driver)."""
    fast = cfg.replace(sensors=dataclasses.replace(cfg.sensors, tcm2=dataclasses.replace(
        cfg.sensors.tcm2, baudrate=FAST_BAUD)))
    got = {k: [] for k in (MotionPakSample, DepthSample, ThrustSample, Tcm2Sample)}
    health = {}
    bus = Bus.open(cfg.zenoh)  # peer, no endpoints, scouting off: this process only
    lock = threading.Lock()

    def keep(msg):
        with lock:
            got[type(msg)].append(msg)
    for kind in got:
        bus.subscribe(kind, keep)
    bus.subscribe(DriverHealth, lambda h: health.__setitem__(h.driver, h))
    channel = f"fixture-{uuid.uuid4().hex[:8]}"
    tx = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    rx = can.Bus(interface="virtual", channel=channel)
    dev = Tcm2Device(fast, [("tcm2", t, None, text) for t, text in tcm2_lines], speed=SPEEDUP_TCM2,
                     streaming=False, hold_until_go=True).start()
    stop = threading.Event()
    threads = [threading.Thread(target=run_can, args=(cfg, bus, stop, rx), daemon=True),
               threading.Thread(target=run_tcm2, args=(fast, bus, stop, dev.port), daemon=True)]
    for th in threads:
        th.start()
    try:
        for m in can_msgs:
            tx.send(m)
        n_words = sum(1 for _t, text in tcm2_lines)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            time.sleep(0.2)
            if dev.words_sent >= n_words and rx.queue.empty():
                break
        time.sleep(0.5)  # the last words on the wire, the last frames through the decoder
    finally:
        stop.set()
        for th in threads:
            th.join(timeout=5)
        dev.stop()
        tx.shutdown()
        rx.shutdown()
        time.sleep(0.2)  # the final health reports
        bus.close()
    return got, health


# ------------------------------------------------------------------------ values vs truth

@pytest.fixture(scope="module")
def zero_error_run():
    from gateway.contract.config import load_config
    from tools.sim.run import simulate
    from tools.sim.truth import Perturbation
    cfg = load_config()
    out = simulate("survey", 3, 12.0, cfg=zero_error_cfg(cfg), perturbation=Perturbation.none())
    got, health = play(cfg, out.can_messages(), out.tcm2_lines())
    return cfg, out, got, health


def _truth_rows(out, t_s):
    tr = np.array(out.truth)
    i = np.clip(np.searchsorted(tr[:, 0], np.asarray(t_s) - 5e-3), 0, len(tr) - 1)
    assert np.abs(tr[i, 0] - t_s).max() < 1e-6   # samples fall on the truth grid
    return tr, i


def test_motionpak_matches_truth_to_resolution(zero_error_run):
    cfg, out, got, _ = zero_error_run
    mp = got[MotionPakSample]
    assert len(mp) == sum(1 for m in out.can_messages() if m.arbitration_id == icd.MP_GYRO)
    assert all(s.valid and not s.partial for s in mp)
    tr, i = _truth_rows(out, [s.t_s for s in mp])
    lsb_gyro = 5.0 / 32768 / cfg.icd.gyro_v_per_rad_s
    err = np.abs(np.array([s.rate_body_rad_s for s in mp]) - tr[i, 11:14])
    assert err.max() <= 0.5 * lsb_gyro + 2e-6   # half an LSB (0.003 deg/s) + the truth file's rounding
    # Specific force (docs/models.md section 3) from the truth by central differences: limited by the
    # differentiation of 100 Hz truth, not by the driver (1 LSB = 1.2 mm/s^2).
    v, w = tr[:, 8:11], tr[:, 11:14]
    dv, dw = np.gradient(v, 0.01, axis=0), np.gradient(w, 0.01, axis=0)
    r_a = cfg.sensors.motionpak.lever_arm_m
    f = np.array([dv[k] + np.cross(w[k], v[k]) + np.cross(dw[k], r_a) + np.cross(w[k], np.cross(w[k], r_a))
                  - icd.G * quat_to_rot(tr[k, 4:8]).T @ [0, 0, 1] for k in i])
    ferr = np.abs(np.array([s.specific_force_body_m_s2 for s in mp]) - f)
    assert np.percentile(ferr, 99) < 2e-3 and ferr.max() < 6e-3
    times = [s.t_s for s in mp]
    assert all(b > a for a, b in zip(times, times[1:]))


def test_depth_matches_truth_to_resolution(zero_error_run):
    cfg, out, got, _ = zero_error_run
    ds = got[DepthSample]
    n0 = cfg.sensors.depth.surface_zero_samples
    assert [s.valid for s in ds[:n0]] == [False] * (n0 - 1) + [True]
    good = ds[n0 - 1:]
    tr, i = _truth_rows(out, [s.t_s for s in good])
    r_d = cfg.sensors.depth.position_m
    truth = np.maximum([tr[k, 3] + (quat_to_rot(tr[k, 4:8]) @ r_d)[2] for k in i], 0.0)
    lsb_m = cfg.icd.depth_full_scale_pa / 4.0 * (5.0 / 32768) / (cfg.vehicle.water_density_kg_m3 * icd.G)
    assert truth.max() > 2.0   # the run dives
    assert np.abs(np.array([s.depth_m for s in good]) - truth).max() < 1.5 * lsb_m  # 2.9 mm


def test_tcm2_matches_readings_and_truth(zero_error_run):
    cfg, out, got, health = zero_error_run
    words = got[Tcm2Sample]
    events = [e for e in out.events if e[0] == "tcm2"]
    assert len(words) == len(events)
    tr, i = _truth_rows(out, [e[2].t_s for e in events])
    B_I = cfg.site.field_ned_ut
    for s, e, k in zip(words, events, i):
        r = e[2]
        assert math.degrees(s.heading_mag_rad) == pytest.approx(icd.wrap_heading_deg(r.heading_deg), abs=1e-9)
        assert (math.degrees(s.pitch_rad), math.degrees(s.roll_rad)) == \
            (pytest.approx(r.pitch_deg, abs=0.05), pytest.approx(r.roll_deg, abs=0.05))
        # The field in {B} is the earth's field rotated into the body: to 0.01 uT resolution.
        assert np.abs(np.array(s.field_body_ut) - quat_to_rot(tr[k, 4:8]).T @ B_I).max() <= 0.0051
    # At rest (the first two seconds at the surface, level) the angles are the truth's.
    for s, e, k in zip(words, events, i):
        if e[2].t_s - out.t0_s < 1.9:
            roll, pitch, yaw = euler_from_quat(tr[k, 4:8])
            tol = math.radians(0.06)
            assert s.pitch_rad == pytest.approx(pitch, abs=tol) and s.roll_rad == pytest.approx(roll, abs=tol)
            h = math.remainder(s.heading_mag_rad + math.radians(cfg.site.declination_deg) - yaw, 2 * math.pi)
            assert abs(h) < tol
    assert health["tcm2"].extra["startups_ok"] == 1 and not health["tcm2"].rejects


def test_thrust_matches_commands(zero_error_run):
    cfg, out, got, _ = zero_error_run
    sent = [m for m in out.can_messages() if m.arbitration_id == icd.THRUST_CMD]
    th = got[ThrustSample]
    assert len(th) == len(sent)
    db = icd.database()
    for s, m in zip(th, sent):
        d = db.decode_message(m.arbitration_id, m.data)
        assert s.demand_pct == [d[f"t{j}"] for j in range(1, 6)] and s.t_s == m.timestamp
        c = np.array(s.demand_pct) / 100.0
        F = np.where(c >= 0, cfg.thrusters.forward_thrust_n, cfg.thrusters.reverse_thrust_n) * c * np.abs(c)
        assert s.force_n == pytest.approx((F if s.enabled else 0 * F).tolist(), abs=1e-12)


# ------------------------------------------------------------------------ counts vs faults

def check_counts(got, health, counts):
    """Every driver counter against the injector's record of what reached the bus."""
    can_h, tcm_h = health["can"], health["tcm2"]
    x = can_h.extra
    a, c, t = counts["adc"], counts["can"], counts["tcm2"]
    assert can_h.frames_seen == sum(c["frames_delivered"].values())
    assert not can_h.rejects
    assert x.get("mp_gaps", 0) == a["conversions_fully_lost"]
    assert x.get("mp_partial_conversions", 0) == a["conversions_partial"]
    assert len(got[MotionPakSample]) == a["conversions_generated"] - a["conversions_fully_lost"]
    assert x.get("mp_accel_clipped_conversions", 0) == a["clipped_frames_delivered"].get("MP_ACCEL", 0)
    assert x.get("mp_gyro_clipped_conversions", 0) == a["clipped_frames_delivered"].get("MP_GYRO", 0)
    assert sum(not s.valid for s in got[MotionPakSample]) == a["ref_fault_conversions"]
    assert x.get("adc1_restarts", 0) == a["bootup_heartbeats_delivered"]
    assert sum(s.restart for s in got[MotionPakSample]) == a["bootup_heartbeats_delivered"]
    assert len(got[DepthSample]) == c["frames_delivered"].get("DEPTH", 0)
    assert x.get("depth_gaps", 0) == c["frames_dropped"].get("DEPTH", 0)
    assert len(got[ThrustSample]) == counts["thrust"]["commands_delivered"]
    assert sum(not s.enabled for s in got[ThrustSample]) == counts["thrust"]["commands_disabled_delivered"]
    assert x.get("thrust_gaps", 0) == c["frames_dropped"].get("THRUST_CMD", 0)
    # TCM2: every corrupted or truncated line rejected, every clean one published.
    assert sum(tcm_h.rejects.values()) == t["lines_corrupted"] + t["lines_truncated"]
    assert len(got[Tcm2Sample]) == t["lines_clean"]
    assert sum("magnetic_distortion" in s.flags for s in got[Tcm2Sample]) == t["lines_e001"]
    assert sum("inclinometer_out_of_range" in s.flags for s in got[Tcm2Sample]) == t["lines_e002"]


def test_fault_counts_through_the_runners(cfg):
    from tools.faults import Fault
    from tools.sim.run import simulate
    # survey_faults has every fault kind; a heavier drop window makes whole conversions vanish.
    out = simulate("survey_faults", 5, 40.0, extra_faults=[Fault("can_drop", 30.0, 2.0, {"p": 0.45})])
    assert out.counts["adc"]["conversions_fully_lost"] > 3
    got, health = play(cfg, out.can_messages(), out.tcm2_lines())
    check_counts(got, health, out.counts)


def _fixture_dirs():
    return sorted(d for d in FIXTURES.glob("*/") if (d / "can.log").exists() and (d / "faults.json").exists())


def truth_calibrated(cfg, d):
    """The configuration with the fixture unit's own calibration (truth_params.json), if any."""
    p = d / "truth_params.json"
    if not p.exists():
        return cfg, False
    cal = json.loads(p.read_text())["calibration"]
    return cfg.replace(calibration=dataclasses.replace(
        cfg.calibration, **{k: (np.array(v) if isinstance(v, list) else v) for k, v in cal.items()})), True


def check_residuals(cfg, d, got, lines):
    """With the unit's calibration inverted, what is left against the truth is the configured
    sensor noise (docs/models.md section 3 error model, the simulator's densities): zero mean, its size."""
    truth = captures.read_truth(d / "truth.csv")
    tt = truth["t"]
    mp = [s for s in got[MotionPakSample] if s.valid and not s.partial and not any(s.gyro_clipped)]
    k = np.searchsorted(tt, [s.t_s for s in mp])
    on_grid = [(s, j) for s, j in zip(mp, k) if j < len(tt) and abs(tt[j] - s.t_s) < 1e-6]
    err = np.array([np.array(s.rate_body_rad_s) - [truth["p"][j], truth["q"][j], truth["r"][j]] for s, j in on_grid])
    sd = cfg.sensors.motionpak.gyro_noise_density_rad_s_sqrt_hz * math.sqrt(cfg.sensors.motionpak.rate_hz)
    assert len(err) > 300
    # Bias left: the drift (instability 0.2 mrad/s); spread: the white noise.
    assert np.abs(err.mean(axis=0)).max() < 5 * cfg.sensors.motionpak.gyro_bias_instability_rad_s + 4 * sd / math.sqrt(len(err))
    assert 0.85 * sd < err.std(axis=0).min() and err.std(axis=0).max() < 1.2 * sd
    # Depth: transducer depth (docs/models.md section 3) from the interpolated truth; spikes excluded.
    faults = json.loads((d / "faults.json").read_text())["log"]
    spikes = {e["detail"]["seq"] for e in faults if e["kind"] == "depth_spike"}
    ds = [s for s in got[DepthSample] if s.valid and s.seq not in spikes]
    r_d = cfg.sensors.depth.position_m
    q = np.column_stack([truth[c] for c in ("qw", "qx", "qy", "qz")])
    z_true = np.maximum(truth["z"] + np.array([(quat_to_rot(qq) @ r_d)[2] for qq in q]), 0.0)
    derr = np.array([s.depth_m for s in ds]) - np.interp([s.t_s for s in ds], tt, z_true)
    sd_d = cfg.sensors.depth.noise_m
    assert abs(derr.mean()) < 4 * sd_d / math.sqrt(len(derr)) + 0.002 and derr.std() < 1.3 * sd_d
    # TCM2 field in {B} (rotation and iron inverted) against R^T B_I; words with E flags excluded.
    p = Tcm2Parser(cfg)
    parsed = [s for t, text in lines if (s := p.feed(t, text)) is not None]
    words = got[Tcm2Sample]
    assert [w.error_code for w in words] == [s.error_code for s in parsed]
    B_I = cfg.site.field_ned_ut
    ferr = []
    for w, s in zip(words, parsed):
        if w.field_valid and not w.flags:
            j = min(np.searchsorted(tt, s.t_s), len(tt) - 1)
            if abs(tt[j] - s.t_s) < 1e-6:
                ferr.append(np.array(w.field_body_ut) - quat_to_rot(q[j]).T @ B_I)
    ferr = np.array(ferr)
    sd_b = cfg.sensors.tcm2.field_noise_ut
    assert len(ferr) > 20
    assert np.abs(ferr.mean(axis=0)).max() < 4 * sd_b / math.sqrt(len(ferr)) + 0.02
    assert ferr.std(axis=0).max() < 1.4 * sd_b


@pytest.mark.skipif(not _fixture_dirs(), reason="no fixtures/*/can.log + faults.json yet")
@pytest.mark.parametrize("d", _fixture_dirs(), ids=lambda d: d.name)
def test_fixture_captures(cfg, d):
    counts = json.loads((d / "faults.json").read_text())["counts"]
    lines = list(captures.read_serial_log(d / "tcm2.log")) if (d / "tcm2.log").exists() else []
    ucfg, have_truth = truth_calibrated(cfg, d)
    got, health = play(ucfg, list(captures.read_can_log(d / "can.log")), lines, timeout_s=120.0)
    check_counts(got, health, counts)
    if have_truth and (d / "truth.csv").exists():
        check_residuals(ucfg, d, got, lines)


# ------------------------------------------------------------------------ BROAD (real data)

@pytest.mark.skipif(not BROAD.exists(), reason="../shared/data/broad not present")
@pytest.mark.parametrize("trial", sorted(p.name for p in BROAD.glob("*/") if (p / "meta.json").exists())
                         if BROAD.exists() else [])
def test_broad_captures_decode_as_meta_says(cfg, trial):
    d = BROAD / trial
    meta = json.loads((d / "meta.json").read_text())
    dec = CanDecoder(cfg)
    mp = []
    for m in captures.read_can_log(d / "can.log"):
        mp += [s for s in dec.feed(m) if isinstance(s, MotionPakSample)]
    mp += [s for s in dec.flush() if isinstance(s, MotionPakSample)]
    assert dec.frames_seen == meta["can"]["frames"] and not dec.counters.rejects
    assert len(mp) == meta["can"]["conversions"]
    assert not any(s.partial for s in mp) and all(s.valid for s in mp) and dec.gaps == 0
    assert sum(any(s.gyro_clipped) for s in mp) == meta["can"]["gyro_clipped_conversions"]
    assert sum(any(s.accel_clipped) for s in mp) == meta["can"]["accel_clipped_conversions"]
    assert mp[0].t_s == pytest.approx(meta["t0_epoch_s"], abs=1e-6)      # conversion k at t0 + k/rate
    assert mp[-1].t_s == pytest.approx(meta["t0_epoch_s"] + (len(mp) - 1) / meta["rate_hz"], abs=1e-6)
    assert mp[1].temperature_c == pytest.approx(meta["can"]["temperature_c"], abs=0.02)
    p = Tcm2Parser(cfg)
    words = [s for t, text in captures.read_serial_log(d / "tcm2.log") if (s := p.feed(t, text)) is not None]
    assert len(words) == meta["tcm2"]["words"] and not p.counters.rejects
    assert sum("inclinometer_out_of_range" in s.flags for s in words) == meta["tcm2"]["words_tilt_out_of_range"]
    assert sum("magnetic_distortion" in s.flags for s in words) == meta["tcm2"]["words_with_distortion_alarm"]
    assert sum("magnetometer_out_of_range" in s.flags for s in words) == meta["tcm2"]["words_mag_out_of_range"]
    # Word k was sampled at t0 + k / rate (meta: end of line = sample + its wire time).
    dt = np.array([s.t_s for s in words]) - meta["t0_epoch_s"]
    assert np.abs(dt - np.round(dt * meta["tcm2"]["rate_hz"]) / meta["tcm2"]["rate_hz"]).max() < 1e-5
