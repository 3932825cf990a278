"""The estimator's targets on the simulator, with comparison rows and speed.

    .venv/bin/python bench/bench_estimator.py [--scenarios survey,manoeuvre,survey_faults]
        [--duration S] [--seed N] [--skip-textbook]

For each scenario (truth parameters perturbed +/-20 %, full sensor error model;
tools/sim): the captures' events go through the drivers' decoders and the estimator exactly as
``kambara replay`` runs them; errors are truth - estimate after 30 s of convergence.

Rows: roll/pitch/heading (deg), depth (m), body velocity (m/s): RMS and max; consistency
(share of samples inside +/-2 sd, per state group); comparison rows on the same run: plain
gyro integration from the true initial attitude (the paper's 5.5, deg/min) and the TCM2's
own angles taken directly; the fault scenario's injected counts (faults.json) next to the
replay summary's; speed (full replay, decoding only, filter only) and a textbook filterpy
ExtendedKalmanFilter of the same model with finite-difference Jacobians on the same
samples, side by side with agreement figures.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ekf.estimator import Estimator  # noqa: E402
from ekf.filter import NBA, NBG, NBM, ND, NDW, NSI, NTG, NTZ, NZ0  # noqa: E402
from ekf.kernels.layout import NOM_SURGE_INERTIA  # noqa: E402
from ekf.kernels.models import surge_inertia_column  # noqa: E402
from ekf.kernels.layout import (ROW_EULER, ROW_POSITION, ROW_SD_EULER, ROW_SD_POSITION,  # noqa: E402
                                ROW_SD_VELOCITY, ROW_VELOCITY, row_in_degrees)
from ekf.quat import euler_from_quat, quat_exp, quat_mult  # noqa: E402
from gateway.contract.config import load_config  # noqa: E402
from gateway.contract.schema import DepthSample, MotionPakSample, Tcm2Sample  # noqa: E402
from tools.replay import Replay, decode_events  # noqa: E402
from tools.sim.run import simulate  # noqa: E402
from tools.sim.truth import transducer_depth_m  # noqa: E402

TARGETS = {"roll": 0.2, "pitch": 0.2, "yaw": 1.0, "depth": 0.02, "u": 0.05, "v": 0.05, "w": 0.05}
GROUPS = {"attitude": ("roll", "pitch", "yaw"), "depth": ("depth",), "velocity": ("u", "v", "w")}
CONVERGE_S = 30.0


def match(rows, truth, t0):
    """(truth rows, estimate rows) matched on the conversion index (both on t0 + k/100); the
    estimate's angles in degrees (the CSV's units, ekf/kernels/layout.py row_in_degrees)."""
    R = row_in_degrees(np.asarray(rows))
    T = np.asarray(truth)
    pos = {k: i for i, k in enumerate(np.round((R[:, 0] - t0) * 100).astype(np.int64))}
    kt = np.round((T[:, 0] - t0) * 100).astype(np.int64)
    pairs = [(i, pos[k]) for i, k in enumerate(kt) if k in pos]
    return T[[a for a, _ in pairs]], R[[b for _, b in pairs]]


def wrap180(a):
    return (np.asarray(a) + 180.0) % 360.0 - 180.0


WET_SETTLE_ROWS = 10


def errors(T, R, t0, r_d, after_s=CONVERGE_S):
    m = (T[:, 0] - t0) >= after_s
    T, R = T[m], R[m]
    eul = np.degrees(np.array([euler_from_quat(q) for q in T[:, 4:8]]))
    e = {n: (wrap180(eul[:, j] - R[:, ROW_EULER + j]), R[:, ROW_SD_EULER + j])
         for j, n in enumerate(("roll", "pitch", "yaw"))}
    # Depth only while the transducer is under water: the simulated vehicle can rise above
    # the surface (the process model has no free surface), where a gauge reads zero; and
    # from a depth sample after it is back in (the rows are 100 Hz, the gauge 20 Hz: 0.1 s),
    # since until then nothing has told the filter where it came back.
    wet = transducer_depth_m(T, r_d) > 0.02
    wet &= np.convolve(~wet, np.ones(WET_SETTLE_ROWS), mode="full")[:len(wet)] == 0
    e["depth"] = (T[wet, 3] - R[wet, ROW_POSITION + 2], R[wet, ROW_SD_POSITION + 2])
    for j, n in enumerate("uvw"):
        e[n] = (T[:, 8 + j] - R[:, ROW_VELOCITY + j], R[:, ROW_SD_VELOCITY + j])
    return e, T


def rms(a):
    return float(np.sqrt(np.mean(np.square(a))))


def gyro_integration(samples, T, t0):
    """The paper's 5.5: integrate the (calibrated) gyro from the true initial attitude; the
    attitude error after each minute, deg/min (mean over the run's whole minutes)."""
    imu = [s for s in samples if isinstance(s, MotionPakSample) and s.valid and s.rate_body_rad_s is not None]
    q = T[0, 4:8].copy()
    tq = {round((T[i, 0] - t0) * 100): T[i, 4:8] for i in range(len(T))}
    t_prev, w_prev = imu[0].t_s, np.asarray(imu[0].rate_body_rad_s)
    errs = []
    for s in imu[1:]:
        w = np.asarray(s.rate_body_rad_s)
        q = quat_mult(q, quat_exp(0.5 * (w + w_prev) * (s.t_s - t_prev)))
        q /= np.linalg.norm(q)
        t_prev, w_prev = s.t_s, w
        k = round((s.t_s - t0) * 100)
        if k % 6000 == 0 and k in tq:
            qt = tq[k]
            d = quat_mult(np.array([qt[0], -qt[1], -qt[2], -qt[3]]), q)
            errs.append(math.degrees(2 * math.acos(min(1.0, abs(d[0])))))
    if not errs:
        return float("nan")
    return float(np.mean(np.array(errs) / np.arange(1, len(errs) + 1)))


def tcm2_own(samples, T, t0, decl_deg, after_s=CONVERGE_S):
    """The TCM2's own angles vs truth at their sample times (nearest truth row)."""
    tt = T[:, 0]
    eul = np.degrees(np.array([euler_from_quat(q) for q in T[:, 4:8]]))
    out = {"roll": [], "pitch": [], "yaw": []}
    for s in samples:
        if not isinstance(s, Tcm2Sample) or s.t_s - t0 < after_s:
            continue
        i = min(max(np.searchsorted(tt, s.t_s), 0), len(tt) - 1)
        if s.tilt_valid:
            out["roll"].append(eul[i, 0] - math.degrees(s.roll_rad))
            out["pitch"].append(eul[i, 1] - math.degrees(s.pitch_rad))
        if s.heading_valid:
            out["yaw"].append(wrap180(eul[i, 2] - (math.degrees(s.heading_mag_rad) + decl_deg)))
    return {k: (rms(v), float(np.max(np.abs(v)))) for k, v in out.items() if v}


def decode(cfg, events):
    return decode_events(cfg, events)


def run_scenario(name, seed, duration_s, cfg, out=None):
    t = time.perf_counter()
    if out is None:
        out = simulate(name, seed=seed, duration_s=duration_s)
    sim_s = time.perf_counter() - t
    span = out.truth[-1][0] - out.t0_s
    rep = Replay(cfg)
    t = time.perf_counter()
    rep.run_events(out.events)
    replay_s = time.perf_counter() - t
    t = time.perf_counter()
    samples = decode(cfg, out.events)
    decode_s = time.perf_counter() - t
    est = Estimator(cfg)
    t = time.perf_counter()
    for s in samples:
        est.push(s)
    est.flush()
    filter_s = time.perf_counter() - t
    T, R = match(rep.rows, out.truth, out.t0_s)
    e, Tm = errors(T, R, out.t0_s, cfg.sensors.depth.position_m)
    res = {"name": name, "span": span, "errors": e, "summary": rep.summary(), "counts": out.counts,
           "speed": {"replay_x": span / replay_s, "decode_x": span / decode_s, "filter_x": span / filter_s,
                     "filter_us_per_conversion": filter_s / max(1, est.counts.conversions) * 1e6,
                     "replay_us_per_conversion": replay_s / max(1, est.counts.conversions) * 1e6},
           "gyro_deg_min": gyro_integration(samples, np.asarray(out.truth), out.t0_s),
           "tcm2": tcm2_own(samples, np.asarray(out.truth), out.t0_s, cfg.site.declination_deg),
           "samples": samples, "out": out, "sim_s": sim_s, "replay": rep}
    # The heading target's "at worst through a 15 uT disturbance": the largest heading error
    # inside each mag_disturbance window of the scenario's fault plan (and 10 s after it).
    from tools.sim.scenarios import make
    tt = Tm[:, 0] - out.t0_s
    res["disturbance_yaw_max"] = [
        (f.t_s, f.duration_s, float(np.max(np.abs(e["yaw"][0][(tt >= f.t_s) & (tt <= f.t_s + f.duration_s + 10.0)]))))
        for f in make(name, cfg, seed, duration_s).faults if f.kind == "mag_disturbance"]
    return res


def print_scenario(r, factor=1.0):
    e = r["errors"]
    print(f"\n== {r['name']} ({r['span']:.0f} s, errors after {CONVERGE_S:.0f} s; target x{factor:g}) ==")
    print(f"{'quantity':10s} {'RMS':>9s} {'max':>9s} {'target':>8s}  {'in 2sd':>7s}   TCM2 own RMS / max")
    for k, (err, sd) in e.items():
        tgt = TARGETS[k] * factor
        tc = r["tcm2"].get(k)
        tcs = f"{tc[0]:7.3f} / {tc[1]:6.2f}" if tc else ""
        ok = "ok" if rms(err) <= tgt else "MISS"
        print(f"{k:10s} {rms(err):9.4f} {np.max(np.abs(err)):9.4f} {tgt:8.3f} {ok:>4s} "
              f"{np.mean(np.abs(err) <= 2 * sd):6.3f}   {tcs}")
    for g, ks in GROUPS.items():
        inside = np.concatenate([np.abs(e[k][0]) <= 2 * e[k][1] for k in ks])
        print(f"consistency {g:9s}: {inside.mean():.3f} of samples inside +/-2 sd (target >= 0.90)")
    for t_s, d_s, mx in r.get("disturbance_yaw_max", []):
        print(f"heading through the magnetic disturbance at {t_s:.0f}-{t_s + d_s:.0f} s (+10 s): max {mx:.2f} deg"
              f" (target <= 3) {'ok' if mx <= 3.0 else 'MISS'}")
    beats = all(rms(e[k][0]) < r["tcm2"][k][0] for k in ("roll", "pitch") if k in r["tcm2"])
    print(f"roll/pitch better than the TCM2's own inclinometer on every axis: {'yes' if beats else 'NO'}")
    print(f"plain gyro integration from the true start (paper 5.5): {r['gyro_deg_min']:.2f} deg/min")
    sp = r["speed"]
    # Wall clock, on the simulator's can.Message events a message at a time (the live
    # drivers' path), and the estimator pushed a sample object at a time with a row callback
    # (the live service's path). The file replay's speed is bench/bench_replay.py's.
    print(f"speed, live paths (wall clock): events through decoders and estimator {sp['replay_x']:.0f}x real time "
          f"({sp['replay_us_per_conversion']:.0f} us/conversion), decoding alone {sp['decode_x']:.0f}x, "
          f"estimator alone {sp['filter_x']:.0f}x ({sp['filter_us_per_conversion']:.0f} us/conversion)")


def depth_gated_at(cfg, samples, t_spikes, after_s=0.25):
    """The depth readings the estimator gated: how many fell on an injected spike (rejected
    at most ``after_s`` after it: the reorder buffer releases a reading 0.1 s late), how many
    elsewhere, and the depth readings seen (for the gate's expected false alarms)."""
    est, last, on, other, n = Estimator(cfg), 0, 0, 0, 0
    for smp in samples:
        est.push(smp)
        if isinstance(smp, DepthSample):
            n += 1
            g = est.counts.rejected.get("depth", 0)
            if g != last:
                hit = any(0.0 <= smp.t_s - t <= after_s for t in t_spikes)
                on, other, last = on + hit * (g - last), other + (not hit) * (g - last), g
    return on, other, n


def print_faults(r, cfg):
    s, c = r["summary"], r["counts"]
    est = s["estimator"]
    spikes = [f["t"] for f in r["out"].fault_log if f["kind"] == "depth_spike" and f["event"] == "at"]
    on, other, n = depth_gated_at(cfg, r["samples"], spikes)
    print("\nfault scenario: injected (faults.json counts) vs replay summary")
    rows = [
        ("lost conversions", c["adc"]["conversions_fully_lost"], s["can"]["lost_conversions"]),
        ("rejected TCM2 words", c["tcm2"]["lines_corrupted"] + c["tcm2"]["lines_truncated"],
         s["tcm2"]["rejected_words"]),
        ("depth spikes gated", c["depth"]["spikes_gated_worthy"], est["gated"].get("depth", 0)),
        ("magnetometer words disturbed (E001) / held out", c["tcm2"]["lines_e001"], est["gated"].get("magnetometer", 0)),
        ("reference-fault conversions / skipped", c["adc"]["ref_fault_conversions"],
         est["skipped_invalid"].get("imu", 0)),
        ("THRUST_CMD disabled / time kinematic (s)", c["thrust"]["commands_disabled_delivered"],
         est["time_in_mode_s"].get("kinematic", 0.0)),
    ]
    for name, inj, got in rows:
        print(f"  {name:45s} {inj:>8} {got:>10}")
    p_false = 1.0 - cfg.estimator.gate_probability
    print(f"  depth readings gated: {on} on the {len(spikes)} injected spikes, {other} elsewhere"
          f" (a gate at {cfg.estimator.gate_probability} expects {p_false * n:.1f} false alarms in {n} readings)")
    guard = est.get("compass", {})
    print(f"  compass guard: held out by norm {guard.get('disturbed_norm', 0)}, dip {guard.get('disturbed_dip', 0)},"
          f" innovation {guard.get('disturbed_innovation', 0)}; hard-iron relearns {guard.get('relearns', 0)}"
          " (words fused while re-learning are not held out)")
    print(f"  resets {est['resets']}, late dropped {est['late_dropped']}")


# ---------------------------------------------------------------------- textbook EKF

class TextbookEKF:
    """filterpy's ExtendedKalmanFilter over the full nominal state [v, w, r, q, T, b_g, b_a,
    d, b_m, d_w, g_1..5, z_0, e_si, z_tilt, k_u] (44 numbers, q as four), the same process and sensor models and
    noises, Jacobians by central finite differences, filterpy's own predict/update. Model
    mode only."""

    def __init__(self, cfg, ekf_fast):
        from filterpy.kalman import ExtendedKalmanFilter
        from ekf.filter import NE, NN
        from ekf.quat import quat_tangent
        self.f = ekf_fast          # for the models and the noise values only
        self.kf = ExtendedKalmanFilter(dim_x=NN, dim_z=7)
        x = ekf_fast.xn.copy()
        self.kf.x = x.reshape(-1, 1)
        G = self._G(x, quat_tangent)
        self.kf.P = G @ ekf_fast.P @ G.T + np.diag([0.0] * 9 + [1e-12] * 4 + [0.0] * (NN - 13))
        self.force = ekf_fast.force_n.copy()
        self.t = ekf_fast.t
        self.tangent = quat_tangent
        self.NE, self.NN = NE, NN

    @staticmethod
    def _G(x, quat_tangent):
        from ekf.filter import NE, NN
        G = np.zeros((NN, NE))
        G[0:9, 0:9] = np.eye(9)
        G[9:13, 9:12] = quat_tangent(x[9:13])
        G[13:NN, 12:NE] = np.eye(NN - 13)
        return G

    def nu_dot(self, x, q, force):
        """The filter's dnu/dt: the model with the thrust gains and the surge inertia, plus d and d_w."""
        nd = self.f.model.nu_dot(x[0:6], q, force * (1.0 + x[NTG]))
        c = np.empty(6)
        surge_inertia_column(self.f.par, x[0:6], nd[0], c)
        nd += x[NOM_SURGE_INERTIA] * c
        nd[0:3] += x[ND]
        nd[3:6] += x[NDW]
        return nd

    def fx(self, x, dt, force):
        f = self.f
        out = x.copy()
        q = x[9:13] / np.linalg.norm(x[9:13])
        nd = self.nu_dot(x, q, force)
        d14 = f.model.f(np.r_[x[0:9], q, x[13]], force)
        out[0:6] = x[0:6] + dt * nd
        out[6:9] = x[6:9] + dt * d14[6:9]
        qn = q + dt * d14[9:13]
        out[9:13] = qn / np.linalg.norm(qn)
        out[ND] = x[ND] * math.exp(-dt / f.tau_d)
        out[NDW] = x[NDW] * math.exp(-dt / f.tau_dw)
        return out

    def jac(self, fun, x, *a, eps=1e-6):
        y0 = fun(x, *a)
        J = np.empty((len(y0), len(x)))
        for i in range(len(x)):
            dx = np.zeros(len(x))
            dx[i] = eps
            J[:, i] = (fun(x + dx, *a) - fun(x - dx, *a)) / (2 * eps)
        return J

    def predict(self, t, force_cmd):
        dt = t - self.t
        if dt <= 0:
            return
        tau = self.f.cfg.thrusters.time_constant_s
        self.force += (1.0 - math.exp(-dt / tau)) * (np.asarray(force_cmd) - self.force)
        x = self.kf.x.ravel()
        self.kf.F = self.jac(self.fx, x, dt, self.force)
        f = self.f
        q = x[9:13] / np.linalg.norm(x[9:13])
        # process noise: the fast filter's Q (error state) mapped through the same G
        Qe = np.zeros((self.NE, self.NE))
        i3 = np.diag_indices(3)
        Qe[0:3, 0:3][i3] = f.q_model_lin_white * dt
        Qe[3:6, 3:6][i3] = f.q_model_ang * dt
        w = x[3:6]
        Qe[9:12, 9:12][i3] = f.gyro_scale_sd ** 2 * float(w @ w) * dt
        Qe[12, 12] = f.q_temp * dt
        Qe[13:16, 13:16][i3] = f.q_bg * dt
        Qe[16:19, 16:19][i3] = f.q_ba * dt
        phi = math.exp(-dt / f.tau_d)
        Qe[19:22, 19:22][i3] = f._sd_d2 * (1 - phi * phi)
        Qe[22:25, 22:25][i3] = f.q_bm * dt
        phw = math.exp(-dt / f.tau_dw)
        Qe[25:28, 25:28][i3] = f._sd_dw2 * (1 - phw * phw)
        G = self._G(np.r_[x[0:9], q, x[13:]], self.tangent)
        self.kf.Q = G @ Qe @ G.T
        self._force_dt = dt

        def predict_x(u=0):
            self.kf.x = self.fx(x, dt, self.force).reshape(-1, 1)
        self.kf.predict_x = predict_x
        self.kf.predict()
        self.t = t

    def _norm(self):
        x = self.kf.x.ravel()
        x[9:13] /= np.linalg.norm(x[9:13])
        self.kf.x = x.reshape(-1, 1)

    def _update(self, z, h, R):
        H = self.jac(h, self.kf.x.ravel())
        self.kf.update(np.asarray(z, float).reshape(-1, 1), lambda x: H, lambda x: h(x.ravel()).reshape(-1, 1), R=R)
        self._norm()

    def imu(self, s):
        f = self.f
        sm = f.sensors

        def h(x):
            q = x[9:13] / np.linalg.norm(x[9:13])
            x14 = np.r_[x[0:9], q, x[13]]
            nd = self.nu_dot(x, q, self.force)
            a = sm.accelerometer(x14, nd)[0] + x[NBA]
            return np.r_[x[3:6] + x[NBG], a, x[13]]
        z = np.r_[s.rate_body_rad_s, s.specific_force_body_m_s2, s.temperature_c]
        R = np.diag([f.q_gyro * f.rate_hz] * 3 + [f.q_accel * f.rate_hz + f.q_model_ang * f.rate_hz * float(f.r_a @ f.r_a)] * 3
                    + [f.cfg.sensors.motionpak.temperature_noise_c ** 2])
        self._update(z, h, R)

    def depth(self, s):
        sm = self.f.sensors

        def h(x):
            q = x[9:13] / np.linalg.norm(x[9:13])
            return sm.depth(np.r_[x[0:9], q, x[13]])[0] + x[NZ0]
        self._update([s.depth_m], h, np.array([[self.f.cfg.sensors.depth.noise_m ** 2]]))

    def mag(self, s):
        sm = self.f.sensors

        def h(x):
            q = x[9:13] / np.linalg.norm(x[9:13])
            e = x[NSI]
            S = np.eye(3) + np.array([[e[0], e[3], e[4]], [e[3], e[1], e[5]], [e[4], e[5], e[2]]])
            return S @ sm.magnetometer(np.r_[x[0:9], q, x[13]])[0] + x[NBM]
        self._update(s.field_body_ut, h, np.eye(3) * self.f.r_mag)

    def incl(self, s):
        f = self.f
        sm = f.sensors

        def h(x):
            q = x[9:13] / np.linalg.norm(x[9:13])
            nd = self.nu_dot(x, q, self.force)
            return sm.tcm2_inclinometer(np.r_[x[0:9], q, x[13]], nd)[0] + x[NTZ]
        sd = math.radians(f.cfg.sensors.tcm2.tilt_noise_deg)
        self._update([s.pitch_rad, s.roll_rad], h, np.eye(2) * sd * sd)

    def euler_deg(self):
        x = self.kf.x.ravel()
        e = np.degrees(euler_from_quat(x[9:13] / np.linalg.norm(x[9:13])))
        e[2] %= 360.0
        return e


def textbook_comparison(cfg, samples, t_start_s, seconds):
    """Run the fast estimator to t_start, hand its state to the textbook EKF, then run both
    over the next ``seconds`` on the same samples (sensor-time order)."""
    from gateway.contract.schema import ThrustSample
    t0 = samples[0].t_s
    samples = sorted(samples, key=lambda s: s.t_s)
    est = Estimator(cfg)
    i = 0
    while samples[i].t_s - t0 < t_start_s:
        est.push(samples[i])
        i += 1
    est.flush()
    assert est.mode == "model", est.mode
    tb = TextbookEKF(cfg, est.ekf)
    seg = [s for s in samples[i:] if s.t_s - t0 < t_start_s + seconds]
    # fast filter on the segment (the estimator around it, as in the product)
    rows = []
    est.on_state = rows.append
    t = time.perf_counter()
    for s in seg:
        est.push(s)
    est.flush()
    fast_s = time.perf_counter() - t
    # textbook
    thrust = next((s for s in reversed(samples[:i]) if isinstance(s, ThrustSample)), None)   # the estimator's last
    out = []
    t = time.perf_counter()
    for s in seg:
        if isinstance(s, ThrustSample):
            thrust = s
            continue
        force = thrust.force_n if thrust is not None and thrust.enabled and not thrust.emergency_stop else [0.0] * 5
        tb.predict(s.t_s, force)
        if isinstance(s, MotionPakSample):
            if s.valid and s.rate_body_rad_s is not None and s.specific_force_body_m_s2 is not None:
                tb.imu(s)
            x = tb.kf.x.ravel()
            out.append((s.t_s, *tb.euler_deg(), *x[0:3]))
        elif isinstance(s, DepthSample) and s.valid:
            tb.depth(s)
        elif isinstance(s, Tcm2Sample):
            if s.field_valid:
                tb.mag(s)
            if s.tilt_valid:
                tb.incl(s)
    tb_s = time.perf_counter() - t
    R = np.asarray(rows)
    O = np.asarray(out)
    n = min(len(R), len(O))
    d_att = np.abs(wrap180(np.degrees(R[:n, ROW_EULER:ROW_EULER + 3]) - O[:n, 1:4])).max(axis=0)   # rows are SI
    d_vel = np.abs(R[:n, ROW_VELOCITY:ROW_VELOCITY + 3] - O[:n, 4:7]).max(axis=0)
    conv = sum(isinstance(s, MotionPakSample) for s in seg)
    print(f"\n== textbook filterpy ExtendedKalmanFilter (finite-difference Jacobians) vs this filter,"
          f" {seconds:.0f} s of the survey from t={t_start_s:.0f} s ==")
    print(f"  textbook: {tb_s / conv * 1e6:8.0f} us/conversion   this filter: {fast_s / conv * 1e6:6.0f} us/conversion"
          f"   ratio {tb_s / fast_s:.1f}x (target >= 10x)")
    print(f"  agreement (max |difference|): roll/pitch/yaw {d_att[0]:.4f} / {d_att[1]:.4f} / {d_att[2]:.4f} deg,"
          f" u/v/w {d_vel[0]:.4f} / {d_vel[1]:.4f} / {d_vel[2]:.4f} m/s")


def carried_compass(cfg, survey, cold):
    """The same manoeuvre run (same vehicle, same samples) starting from the compass
    calibration the survey dive learned (gateway/services/compass_keep.py), as the vehicle runs
    with ``estimator.compass_file``: its compass swing then starts from a known hard iron."""
    import tempfile
    from gateway.services import compass_keep as compass
    ekf = survey["replay"].est.ekf
    fit = compass.learned(cfg, ekf, survey["summary"]["estimator"]["fused"].get("magnetometer", 0))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "compass.toml"
        path.write_text(compass.compass_toml(fit, "kambara"))
        warm_cfg = load_config(path)
    print(f"\ncompass learned on the survey dive: residual hard iron {np.round(fit.residual_hard_ut, 3).tolist()} uT"
          f" (sd {np.round(fit.sd_hard_ut, 3).tolist()}), carried into the manoeuvre")
    r = run_scenario("manoeuvre", cold["out"].seed, cold["span"], warm_cfg,
                     out=cold["out"])
    r["name"] = "manoeuvre, compass carried from the survey dive"
    return r


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default="survey,manoeuvre,survey_faults")
    ap.add_argument("--duration", type=float, default=None, help="seconds per scenario (default: 600/300/600)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--skip-textbook", action="store_true")
    a = ap.parse_args()
    import logging
    logging.disable(logging.WARNING)
    cfg = load_config()
    default = {"survey": 600.0, "manoeuvre": 300.0, "survey_faults": 600.0}
    survey = None
    for name in a.scenarios.split(","):
        r = run_scenario(name, a.seed, a.duration or default[name], cfg)
        print_scenario(r, 2.0 if name == "survey_faults" else 1.0)
        if name == "survey_faults":
            print_faults(r, cfg)
        if name == "survey":
            survey = r
        if name == "manoeuvre" and survey is not None:
            print_scenario(carried_compass(cfg, survey, r), 1.0)
    if not a.skip_textbook:
        if survey is None:
            survey = run_scenario("survey", a.seed, 120.0, cfg)
        textbook_comparison(cfg, survey["samples"], 40.0, 20.0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
