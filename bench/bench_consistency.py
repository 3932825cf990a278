"""Is the estimator's sd honest across units? A sweep of simulated vehicles (truth +/-20 %,
every ICD section 5 sensor term drawn per seed), each replayed as ``kambara replay`` runs.

    .venv/bin/python bench/bench_consistency.py [--seeds 20] [--scenarios survey,manoeuvre,survey_faults]
        [--durations 600,300,600] [--cache DIR] [--jobs 2]

Per scenario and axis (roll, pitch, yaw, x, y, z, u, v, w; errors truth - estimate after 30 s):
the share of rows inside +/-2 sd on the median seed and on the worst one, the RMS error on
the median and the worst seed (against the estimator's targets, x2 in the fault scenario),
and the mean normalised squared error e^2/sd^2 (the one-axis NEES; 1 when the sd is right,
> 1 overconfident). Targets: inside 2 sd >= 0.90 on the median seed and >= 0.80 on the worst,
RMS within target on the median and within 1.5x target on the worst.

``--cache DIR`` keeps each simulated capture (DIR/<scenario>-<seed>/) so that a second run
replays only; the simulator is the slow part (about 15x real time).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.bench_estimator import CONVERGE_S, TARGETS, errors, match, rms  # noqa: E402
from ekf.kernels.layout import row_from_degrees  # noqa: E402
from gateway.contract.config import load_config  # noqa: E402

AXES = ("roll", "pitch", "yaw", "x", "y", "z", "u", "v", "w")
UNITS = {"roll": "deg", "pitch": "deg", "yaw": "deg", "x": "m", "y": "m", "z": "m", "u": "m/s", "v": "m/s",
         "w": "m/s"}
DEFAULT_DURATIONS = {"survey": 600.0, "manoeuvre": 300.0, "survey_faults": 600.0}
FAULT_FACTOR = {"survey_faults": 2.0}


def capture(scenario: str, seed: int, duration_s: float, root: Path) -> Path:
    """The simulated capture of (scenario, seed), written once into root."""
    from tools.sim.cli import write_outputs
    from tools.sim.run import Simulation
    d = root / f"{scenario}-{seed}-{duration_s:g}"
    if not (d / "truth_params.json").is_file():
        write_outputs(Simulation(scenario, seed, duration_s, load_config()), d)
    return d


def axis_errors(d: Path, cfg) -> dict:
    """{axis: (error, sd)} of one replayed capture."""
    from tools.replay import replay_files
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "state.csv"
        replay_files(cfg, d / "can.log", d / "tcm2.log", out, progress=False)
        R = row_from_degrees(np.loadtxt(out, delimiter=",", skiprows=1))
    T = np.loadtxt(d / "truth.csv", delimiter=",", skiprows=1)
    t0 = T[0, 0]
    Tm, Rm = match(R, T, t0)
    e, _ = errors(Tm, Rm, t0, cfg.sensors.depth.position_m)
    e["z"] = e.pop("depth")
    late = (Tm[:, 0] - t0) >= CONVERGE_S
    for j, n in enumerate("xy"):
        e[n] = ((Tm[late, 1 + j] - Tm[0, 1 + j]) - Rm[late, 1 + j], Rm[late, 18 + j])
    return {k: e[k] for k in AXES}


def one(job) -> tuple:
    scenario, seed, duration_s, root = job
    cfg = load_config()
    e = axis_errors(capture(scenario, seed, duration_s, Path(root)), cfg)
    return scenario, seed, {k: (float(np.mean(np.abs(err) <= 2 * sd)), rms(err),
                                float(np.mean(np.square(err) / np.square(sd)))) for k, (err, sd) in e.items()}


def report(scenario: str, results: dict) -> bool:
    """Print one scenario's table; True when every target holds."""
    factor = FAULT_FACTOR.get(scenario, 1.0)
    seeds = sorted(results)
    print(f"\n== {scenario}: {len(seeds)} seeds (errors after {CONVERGE_S:.0f} s; accuracy target x{factor:g}) ==")
    print(f"{'axis':6s} {'in 2sd median':>13s} {'worst (seed)':>13s} {'RMS median':>11s} {'worst (seed)':>15s}"
          f" {'target':>7s} {'NEES median':>11s} {'max':>8s}  verdict")
    ok_all = True
    for k in AXES:
        share = np.array([results[s][k][0] for s in seeds])
        err = np.array([results[s][k][1] for s in seeds])
        nees = np.array([results[s][k][2] for s in seeds])
        iw, ie = int(np.argmin(share)), int(np.argmax(err))
        tgt = TARGETS.get("depth" if k == "z" else k)
        tgt = tgt * factor if tgt is not None else None
        ok = np.median(share) >= 0.90 and share[iw] >= 0.80
        if tgt is not None:
            ok = ok and np.median(err) <= tgt and err[ie] <= 1.5 * tgt
        ok_all &= bool(ok)
        ts = f"{tgt:7.3f}" if tgt is not None else f"{'-':>7s}"
        print(f"{k:6s} {np.median(share):13.3f} {share[iw]:8.3f} ({seeds[iw]:2d}) {np.median(err):11.4f}"
              f" {err[ie]:10.4f} ({seeds[ie]:2d}) {ts} {np.median(nees):11.2f} {nees.max():8.1f}  "
              f"{'ok' if ok else 'MISS'}  [{UNITS[k]}]")
    return ok_all


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--scenarios", default="survey,manoeuvre,survey_faults")
    ap.add_argument("--durations", default=None, help="comma list per scenario, s (default 600,300,600)")
    ap.add_argument("--cache", type=Path, default=None, help="keep the simulated captures here")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args(argv)
    names = a.scenarios.split(",")
    durs = [float(x) for x in a.durations.split(",")] if a.durations else [DEFAULT_DURATIONS[n] for n in names]
    with tempfile.TemporaryDirectory() as tmp:
        root = a.cache or Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        jobs = [(n, s, d, str(root)) for n, d in zip(names, durs)
                for s in range(a.first_seed, a.first_seed + a.seeds)]
        res: dict = {n: {} for n in names}
        with ProcessPoolExecutor(a.jobs) as ex:
            for n, s, r in ex.map(one, jobs):
                res[n][s] = r
    ok = all([report(n, res[n]) for n in names])
    print(f"\nevery target on every scenario: {'yes' if ok else 'NO'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
