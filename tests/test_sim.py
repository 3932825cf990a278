"""The simulated Kambara: determinism, truth against physics, the sensor error model, and the
fault counts of faults.json against what is really in the capture files."""
from __future__ import annotations

import dataclasses

import json
import math

import numpy as np
import pytest

from gateway.contract import icd
from ekf.quat import euler_from_quat, quat_from_euler
from ekf.sensors import SensorModels
from ekf.state import make_state
from gateway.cli import main as kambara
from tools import captures
from tools.faults import Fault
from tools.sim.autopilot import SetPoint
from tools.sim.cli import write_outputs
from tools.sim.run import Simulation, simulate, stream
from tools.sim.scenarios import SURFACE_HOLD_S, Scenario, surface_depth_m
from tools.sim.sensors import MotionPakAdc, Tcm2Module
from tools.sim.truth import Perturbation, perturb


def _hold(cfg, depth_m=1.0, heading_deg=30.0, speed=0.3, duration=30.0, faults=()):
    """A scenario holding one set-point from the surface start."""
    z0 = surface_depth_m(cfg)
    sp = SetPoint(depth_m=depth_m, heading_rad=math.radians(heading_deg), speed_m_s=speed)
    surf = SetPoint(depth_m=z0)
    x0 = make_state(r=(0.0, 0.0, z0), q=quat_from_euler(0.0, 0.0, 0.0))
    return Scenario("hold", 0, duration, lambda t: surf if t < SURFACE_HOLD_S else sp, x0, list(faults))


# ---------------------------------------------------------------- determinism and the CLI

def test_cli_outputs_byte_identical_for_a_seed(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for d, seed in ((a, 7), (b, 7), (c, 8)):
        assert kambara(["sim", "--scenario", "survey_faults", "--seed", str(seed), "--duration", "6",
                        "--out", str(d)]) == 0
    names = ["can.log", "tcm2.log", "truth.csv", "faults.json", "truth_params.json"]
    for n in names:
        assert (a / n).read_bytes() == (b / n).read_bytes(), n
    assert (a / "can.log").read_bytes() != (c / "can.log").read_bytes()
    assert (a / "truth.csv").read_text().splitlines()[0] == "t,x,y,z,qw,qx,qy,qz,u,v,w,p,q,r"
    # every file reads back through the capture readers
    assert len(list(captures.read_can_log(a / "can.log"))) > 1800
    assert len(list(captures.read_serial_log(a / "tcm2.log"))) >= 40  # (1.5 s of it silent)
    assert len(captures.read_truth(a / "truth.csv")["t"]) == 601


def test_cli_fault_switches(tmp_path, capsys):
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps([{"kind": "depth_spike", "t_s": 2.5, "params": {"magnitude_m": 4.0}},
                                {"kind": "tcm2_silent", "t_s": 1.0, "duration_s": 1.0, "enabled": False}]))
    out = tmp_path / "o"
    assert kambara(["sim", "--scenario", "survey", "--duration", "4", "--faults", str(plan), "--out", str(out)]) == 0
    c = json.loads((out / "faults.json").read_text())["counts"]
    assert c["depth"]["spikes_delivered"] == 1 and c["tcm2"]["readings_silenced"] == 0
    assert kambara(["sim", "--scenario", "survey_faults", "--duration", "4", "--disable", "can_drop",
                    "--disable", "adc_restart", "--out", str(out)]) == 0
    doc = json.loads((out / "faults.json").read_text())
    assert not {"can_drop", "adc_restart"} & {e["kind"] for e in doc["log"]}
    assert doc["counts"]["can"]["frames_dropped"] == {} and doc["counts"]["adc"]["restarts"] == 0
    assert kambara(["sim", "--scenario", "survey", "--duration", "1", "--disable", "nonsense", "--out", str(out)]) == 2
    assert "nonsense" in capsys.readouterr().err


def test_stream_equals_simulate(cfg):
    out = simulate("manoeuvre", 3, 2.0, cfg)
    ev = list(stream("manoeuvre", 3, 2.0, cfg))
    assert len(ev) == len(out.events)
    for e1, e2 in zip(ev, out.events):
        assert e1[0] == e2[0] and e1[1] == e2[1]
        if e1[0] == "can":
            assert bytes(e1[2].data) == bytes(e2[2].data) and e1[2].arbitration_id == e2[2].arbitration_id
        else:
            assert e1[3] == e2[3]
    times = [e[1] for e in ev]
    assert times == sorted(times)


def test_endless_stream_runs(cfg):
    it = stream("survey", 1, None, cfg)
    first = [next(it) for _ in range(500)]
    assert first[0][2].arbitration_id == icd.ADC1_HEARTBEAT and bytes(first[0][2].data) == b"\x00"
    assert any(e[0] == "tcm2" for e in first)


# ---------------------------------------------------------------- truth against physics

def test_truth_holds_depth_heading_speed(cfg):
    # the autopilot's own holding: without the unmodelled forces (they are ICD 5's, not its)
    calm = dataclasses.replace(Perturbation(), disturbance_force_n=0.0, disturbance_moment_n_m=0.0)
    sim = Simulation(_hold(cfg, depth_m=1.5, heading_deg=40.0, speed=0.3, duration=45.0), 2, 45.0, cfg,
                     perturbation=calm)
    list(sim.events())
    tr = np.array(sim.truth)
    q = tr[:, 4:8]
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    late = tr[tr[:, 0] - tr[0, 0] > 35.0]
    assert np.abs(late[:, 3] - 1.5).max() < 0.05                    # depth within 5 cm
    yaw = np.array([euler_from_quat(r[4:8])[2] for r in late])
    assert np.abs(np.degrees(yaw) - 40.0).max() < 1.5                # heading within 1.5 deg
    assert np.abs(late[:, 8] - 0.3).max() < 0.02                     # surge speed
    assert np.abs(late[:, 9]).max() < 0.05                           # the vehicle cannot sway much
    # the first second: transducer at the surface (the drivers' surface zero)
    d0 = tr[:100, 3] + 0.35
    assert np.abs(d0).max() < 0.02


def test_thrusters_disabled_vehicle_rises(cfg):
    sc = _hold(cfg, depth_m=3.0, duration=20.0, faults=[Fault("thrusters_disabled", 0.0, 20.0)])
    x0 = sc.x0.copy()
    x0[8] = 3.0
    sc.x0 = x0
    out = simulate(sc, 4, 20.0, cfg, perturbation=Perturbation.none())
    tr = np.array(out.truth)
    assert tr[-1, 3] < 3.0 - 0.2                 # slightly buoyant: rises
    assert np.abs(tr[:, 8]).max() < 1e-3         # no surge without thrust
    flags = [m.data[7] for m in out.can_messages() if m.arbitration_id == icd.THRUST_CMD]
    assert flags and all(f & icd.FLAG_ENABLED == 0 for f in flags)


def test_perturbation_is_seeded_and_bounded(cfg):
    a = perturb(cfg, np.random.default_rng(5))
    b = perturb(cfg, np.random.default_rng(5))
    assert a.summary() == b.summary()
    m0, m = cfg.vehicle.mass_kg, a.cfg.vehicle.mass_kg
    assert 0.8 * m0 <= m <= 1.2 * m0 and m != m0
    net = a.cfg.vehicle.water_density_kg_m3 * a.cfg.vehicle.displacement_m3 - m
    assert 0.0 < net < 0.05 * m    # still slightly positively buoyant
    S = np.asarray(a.cfg.calibration.accel_sensitivity)
    assert np.all(np.abs(np.diag(S) - 1) <= 0.02) and np.abs(S - np.diag(np.diag(S))).max() <= math.radians(0.5)
    assert np.all(np.abs(a.thrust_gain - 1) <= 0.05)


def test_perturbation_spans_the_icd_envelope(cfg):
    """Every unit error of ICD section 5 is drawn per seed, uniform across its whole envelope:
    over 300 units each term stays inside its bound and reaches past 90 % of it."""
    G = icd.G
    bounds = {   # name: (values of one unit, bound)
        "gyro bias at 21 degC": (lambda p: np.asarray(p.cfg.calibration.gyro_bias_rad_s)
                                 + 21.0 * np.asarray(p.cfg.calibration.gyro_temp_coeff_rad_s_per_c), math.radians(0.3)),
        "gyro temperature coefficient": (lambda p: p.cfg.calibration.gyro_temp_coeff_rad_s_per_c, math.radians(0.01)),
        "gyro scale": (lambda p: np.diag(p.cfg.calibration.gyro_sensitivity) - 1.0, 0.02),
        "gyro misalignment": (lambda p: _off(p.cfg.calibration.gyro_sensitivity), math.radians(0.5)),
        "accel bias at 21 degC": (lambda p: np.asarray(p.cfg.calibration.accel_bias_m_s2)
                                  + 21.0 * np.asarray(p.cfg.calibration.accel_temp_coeff_m_s2_per_c), 0.030 * G),
        "accel temperature coefficient": (lambda p: p.cfg.calibration.accel_temp_coeff_m_s2_per_c, 0.001 * G),
        "accel scale": (lambda p: np.diag(p.cfg.calibration.accel_sensitivity) - 1.0, 0.02),
        "accel misalignment": (lambda p: _off(p.cfg.calibration.accel_sensitivity), math.radians(0.5)),
        "ADC reference": (lambda p: p.extras.vref_v / 2.5 - 1.0, 0.0004),
        "depth zero offset": (lambda p: p.extras.depth_zero_offset_pa, 2500.0),
        "depth span": (lambda p: p.extras.depth_span, 0.003),
        "excitation": (lambda p: 2.0 * p.extras.excitation_v - 5.0, 0.03),
        "TCM2 tilt zero": (lambda p: p.extras.tcm2_tilt_zero_rad, math.radians(0.2)),
        "TCM2 clock": (lambda p: p.extras.tcm2_clock_ppm, 50.0),
        "hard iron": (lambda p: p.cfg.calibration.mag_hard_iron_ut, 1.0),
        "soft iron": (lambda p: np.asarray(p.cfg.calibration.mag_soft_iron) - np.eye(3), 0.01),
        "water density": (lambda p: p.cfg.vehicle.water_density_kg_m3 / cfg.vehicle.water_density_kg_m3 - 1, 0.002),
    }
    units = [perturb(cfg, np.random.default_rng(s)) for s in range(300)]
    for name, (of, bound) in bounds.items():
        v = np.abs(np.concatenate([np.atleast_1d(np.asarray(of(u), dtype=float)).ravel() for u in units]))
        assert v.max() <= bound * (1 + 1e-9) and v.max() > 0.9 * bound, (name, v.max(), bound)
    offs = [u.extras.tcm2_temp_offset_c for u in units]
    assert 0.3 <= min(offs) < 0.35 and 0.95 < max(offs) <= 1.0
    sym = [np.asarray(u.cfg.calibration.mag_soft_iron) for u in units]
    assert all(np.allclose(s, s.T) for s in sym)
    assert all(u.disturbance[0] > 0 and u.disturbance[1] > 0 for u in units)


def _off(S):
    S = np.asarray(S, dtype=float)
    return S[~np.eye(3, dtype=bool)]


# ---------------------------------------------------------------- the sensor error model

def _adc(cfg, seed=11):
    # errors 3x the default draw: the unit's S, k, b stand well clear of noise and drift
    truth = perturb(cfg, np.random.default_rng(seed), Perturbation().scaled(3.0))
    return truth, MotionPakAdc(cfg, truth, np.random.default_rng(seed + 1))


def test_accelerometer_at_rest_is_S_minus_g_plus_kT_plus_b(cfg):
    truth, adc = _adc(cfg)
    x = make_state(temperature_c=25.0)
    nd = np.zeros(6)
    counts = np.array([adc.sample(0.0, 0, x, nd).counts for _ in range(4000)])
    a = icd.accel_counts_to_m_s2(counts[:, 3:6], cfg.icd)
    cal = truth.cfg.calibration
    expect = np.asarray(cal.accel_sensitivity) @ np.array([0.0, 0.0, -icd.G]) \
        + np.asarray(cal.accel_temp_coeff_m_s2_per_c) * 25.0 + np.asarray(cal.accel_bias_m_s2)
    assert np.allclose(expect, SensorModels(truth.cfg).accelerometer(x, nd)[0])
    # noise sigma/sqrt(N) ~ 0.0006 plus the drift (bias instability 0.002): within 0.01 m/s^2,
    # where the unit's errors (S, k T, b) are several times that
    assert np.abs(a.mean(axis=0) - expect).max() < 0.01
    assert np.abs(expect - np.array([0, 0, -icd.G])).max() > 0.04
    mp = cfg.sensors.motionpak
    sd = mp.accel_noise_density_m_s2_sqrt_hz * math.sqrt(mp.rate_hz)
    assert np.allclose(np.diff(a, axis=0).std(axis=0) / math.sqrt(2), sd, rtol=0.1)


def test_gyro_rate_scale_temperature_and_clipping(cfg):
    truth, adc = _adc(cfg, 21)
    w = np.array([0.3, -0.2, 0.5])
    x = make_state(w=w, temperature_c=15.0)
    counts = np.array([adc.sample(0.0, 0, x, np.zeros(6)).counts for _ in range(3000)])
    g = icd.gyro_counts_to_rad_s(counts[:, 0:3], cfg.icd)
    cal = truth.cfg.calibration
    expect = np.asarray(cal.gyro_sensitivity) @ w + np.asarray(cal.gyro_temp_coeff_rad_s_per_c) * 15.0 \
        + np.asarray(cal.gyro_bias_rad_s)
    assert np.abs(g.mean(axis=0) - expect).max() < 0.001
    # temperature channel and the reference monitor
    assert icd.temperature_counts_to_c(int(np.round(counts[:, 6].mean())), cfg.icd) == pytest.approx(15.0, abs=0.02)
    assert icd.vref_ok(float(icd.counts_to_volts(counts[:, 7].mean(), cfg.icd)), cfg.icd)
    # 250 deg/s is 6.25 V: beyond the ADC's +/-5 V, full scale and status bit0 on MP_GYRO only
    from tools.emulators.frames import encode_conversion
    fast = make_state(w=(0.0, 0.0, math.radians(250.0)))
    conv = adc.sample(0.0, 5, fast, np.zeros(6))
    assert conv.counts[2] == icd.COUNT_MAX
    st = {m.arbitration_id: m.data[7] for m in encode_conversion(conv, 0.0008)}
    assert st[icd.MP_GYRO] & icd.STATUS_CLIPPED and not st[icd.MP_ACCEL] & icd.STATUS_CLIPPED


def test_depth_channel(cfg):
    truth, adc = _adc(cfg, 31)
    x = make_state(r=(0.0, 0.0, 4.0))
    convs = [adc.sample(0.0, 0, x, np.zeros(6)) for _ in range(400)]
    p = icd.depth_gauge_pressure_pa(icd.counts_to_volts([c.counts[8] for c in convs], cfg.icd),
                                    icd.counts_to_volts([c.counts[9] for c in convs], cfg.icd), cfg.icd)
    rho = truth.cfg.vehicle.water_density_kg_m3
    depth = (np.asarray(p) - truth.extras.depth_zero_offset_pa) / (rho * icd.G)
    assert depth.mean() == pytest.approx(4.0 + 0.35, abs=0.01)   # transducer 0.35 m below the CoM
    assert depth.std() == pytest.approx(cfg.sensors.depth.noise_m, rel=0.3)


def test_tcm2_module_heading_tilt_and_range(cfg):
    truth = perturb(cfg, np.random.default_rng(0), Perturbation.none())
    mod = Tcm2Module(cfg, truth, np.random.default_rng(1))
    yaw, pitch, roll = math.radians(100.0), math.radians(8.0), math.radians(-5.0)
    x = make_state(q=quat_from_euler(roll, pitch, yaw))
    rs = [mod.sample(0.0, x, np.zeros(6)) for _ in range(400)]
    heading = np.array([r.heading_deg for r in rs])
    assert heading.mean() == pytest.approx(100.0 - cfg.site.declination_deg, abs=0.3)  # magnetic
    assert np.mean([r.pitch_deg for r in rs]) == pytest.approx(8.0, abs=0.05)
    assert np.mean([r.roll_deg for r in rs]) == pytest.approx(-5.0, abs=0.05)
    assert all(r.error_code == 0 for r in rs)
    f = np.mean([r.field_ut for r in rs], axis=0)
    assert np.linalg.norm(f) == pytest.approx(cfg.site.field_ut, abs=0.1)
    # surge acceleration of 1 m/s^2 tilts the inclinometer's pitch by atan(1/g)
    acc = mod.sample(0.0, make_state(), np.array([1.0, 0, 0, 0, 0, 0]))
    assert acc.pitch_deg == pytest.approx(math.degrees(math.atan2(1.0, icd.G)), abs=1.0)
    # beyond +/-50 deg: clamped and E002
    r = mod.sample(0.0, make_state(q=quat_from_euler(math.radians(60.0), 0.0, 0.0)), np.zeros(6))
    assert r.error_code & 0x002 and r.roll_deg == pytest.approx(50.0)


# ---------------------------------------------------------------- faults.json against the files

@pytest.fixture(scope="module")
def faulty_run(tmp_path_factory):
    from gateway.contract.config import load_config
    from tools.faults import Fault
    d = tmp_path_factory.mktemp("faults")
    # the scenario's plan and a magnet put beside the TCM2 (not in the scenario: a test of its own)
    sim = Simulation("survey_faults", 5, 24.0, load_config(), extra_faults=[Fault("magnet", 20.0, 3.0)])
    doc = write_outputs(sim, d)
    return d, doc


def test_fault_log_has_every_kind(faulty_run):
    d, doc = faulty_run
    kinds = {e["kind"] for e in doc["log"]}
    from tools.faults import KINDS
    assert kinds == set(KINDS)
    assert json.loads((d / "faults.json").read_text())["counts"] == doc["counts"]


def test_can_counts_match_can_log(faulty_run, cfg):
    d, doc = faulty_run
    c = doc["counts"]
    msgs = list(captures.read_can_log(d / "can.log"))
    ts = [m.timestamp for m in msgs]
    assert ts == sorted(ts)
    by_id: dict[int, list] = {}
    for m in msgs:
        by_id.setdefault(m.arbitration_id, []).append(m)
    names = {icd.MP_GYRO: "MP_GYRO", icd.MP_ACCEL: "MP_ACCEL", icd.MP_AUX: "MP_AUX", icd.DEPTH: "DEPTH",
             icd.THRUST_CMD: "THRUST_CMD", icd.ADC1_HEARTBEAT: "ADC1_HEARTBEAT"}
    assert {names[i]: len(v) for i, v in by_id.items()} == c["can"]["frames_delivered"]
    gen, drop = c["can"]["frames_generated"], c["can"]["frames_dropped"]
    assert all(gen[k] - drop.get(k, 0) == c["can"]["frames_delivered"][k] for k in gen)
    assert sum(drop.values()) > 0 and c["can"]["reorder_swaps"] > 0
    adc_ids = (icd.MP_GYRO, icd.MP_ACCEL, icd.MP_AUX, icd.DEPTH)
    adc = [m for m in msgs if m.arbitration_id in adc_ids]
    st = np.array([m.data[7] for m in adc])
    assert int(np.sum(st & icd.STATUS_REF_FAULT > 0)) == c["adc"]["ref_fault_frames_delivered"] > 0
    assert int(np.sum(st & icd.STATUS_FIRST > 0)) == c["adc"]["first_flag_frames_delivered"]
    clipped = {}
    for m in adc:
        if m.data[7] & icd.STATUS_CLIPPED:
            clipped[names[m.arbitration_id]] = clipped.get(names[m.arbitration_id], 0) + 1
    assert clipped == c["adc"]["clipped_frames_delivered"] and clipped
    boots = [m for m in by_id[icd.ADC1_HEARTBEAT] if m.data[0] == icd.NMT_BOOT_UP]
    assert len(boots) == c["adc"]["bootup_heartbeats_delivered"] == 2
    thr = by_id[icd.THRUST_CMD]
    assert sum(1 for m in thr if not m.data[7] & icd.FLAG_ENABLED) == c["thrust"]["commands_disabled_delivered"] > 0
    # conversions with no MotionPak frame at all show up as seq gaps (the restart resets seq)
    gaps, prev = 0, None
    boot_t = boots[1].timestamp
    for m in msgs:
        if m.arbitration_id in (icd.MP_GYRO, icd.MP_ACCEL, icd.MP_AUX):
            s = m.data[6]
            if prev is not None and m.timestamp > boot_t and prev[1] < boot_t:
                prev = None  # seq restarted
            if prev is None or s != prev[0]:
                if prev is not None:
                    gaps += (s - prev[0] - 1) % 256
                prev = (s, m.timestamp)
    assert gaps == c["adc"]["conversions_fully_lost"] > 0


def test_tcm2_counts_match_tcm2_log(faulty_run):
    d, doc = faulty_run
    t = doc["counts"]["tcm2"]
    lines = list(captures.read_serial_log(d / "tcm2.log"))
    assert len(lines) == t["lines_delivered"] == t["readings"] - t["readings_silenced"]

    def valid(text):
        if not text.startswith("$") or "*" not in text:
            return False
        body, cs = text[1:].rsplit("*", 1)
        return cs == icd.tcm2_checksum(body)
    bad = [x for _, x in lines if not valid(x)]
    assert len(bad) == t["lines_corrupted"] + t["lines_truncated"] > 0
    good = [x for _, x in lines if valid(x)]
    assert sum(1 for x in good if "E001" in x) == t["lines_e001"] > 0
    # silence: a gap of at least the configured window in the line times
    times = np.array([tt for tt, _ in lines])
    assert np.diff(times).max() > 1.4


def test_depth_spikes_match(faulty_run, cfg):
    d, doc = faulty_run
    msgs = [m for m in captures.read_can_log(d / "can.log") if m.arbitration_id == icd.DEPTH]
    ok = [m for m in msgs if not m.data[7] & icd.STATUS_REF_FAULT]
    import struct
    raw = np.array([struct.unpack("<hh", bytes(m.data[:4])) for m in ok])
    p = icd.depth_gauge_pressure_pa(icd.counts_to_volts(raw[:, 0], cfg.icd), icd.counts_to_volts(raw[:, 1], cfg.icd),
                                    cfg.icd)
    t = np.array([m.timestamp for m in ok]) - cfg.sensors.depth.latency_s
    depth = (p - p[:20].mean()) / (cfg.vehicle.water_density_kg_m3 * icd.G)
    tr = captures.read_truth(d / "truth.csv")
    sm = SensorModels(cfg)
    arr = captures.truth_array(tr)
    true_d = []
    for ti in t:
        i = min(int(np.searchsorted(arr[:, 0], ti)), len(arr) - 1)
        r = arr[i]
        x = make_state(r=r[1:4], q=r[4:8])
        true_d.append(max(sm.depth(x)[0][0], 0.0))
    err = depth - np.array(true_d)
    assert int(np.sum(np.abs(err) > 0.5)) == doc["counts"]["depth"]["spikes_gated_worthy"] == 3
    assert np.median(np.abs(err)) < 0.03   # water density and noise: centimetres otherwise
