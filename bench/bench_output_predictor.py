"""The output predictor's accuracy: the state published at each conversion's time (the fused
state carried forward by ekf/output_predictor.py) against the fused state itself (on the
reorder window's horizon, today's design), both against the simulator's truth at their own
times, on the estimator bench's scenarios.

    .venv/bin/python bench/bench_output_predictor.py [--scenarios survey,manoeuvre,survey_faults]
        [--duration 120] [--seed 1]

Errors as bench/bench_estimator.py computes them (truth - estimate after 30 s), RMS and max
per quantity; ratio = predicted / fused, target <= 1.10 (within 10 % of the fused state's).
The predicted state is what ``<prefix>/state`` carries; its age on the bus is in
bench/bench_stack.py.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.bench_estimator import CONVERGE_S, errors, match, rms  # noqa: E402
from gateway.contract.config import load_config  # noqa: E402
from tools.predicted_replay import predicted_rows  # noqa: E402
from tools.replay import decode_events  # noqa: E402
from tools.sim.run import simulate  # noqa: E402

TARGET_RATIO = 1.10
QUANTITIES = ("roll", "pitch", "yaw", "north", "east", "depth", "u", "v", "w")
UNITS = {"roll": "deg", "pitch": "deg", "yaw": "deg", "north": "m", "east": "m", "depth": "m", "u": "m/s", "v": "m/s",
         "w": "m/s"}


def horizontal(T, R, t0, r_d) -> dict:
    """bench_estimator's errors, and the horizontal position's (north, east: dead reckoned)."""
    e, Tm = errors(T, R, t0, r_d)
    m = (T[:, 0] - t0) >= CONVERGE_S
    for j, n in enumerate(("north", "east")):
        e[n] = (T[m, 1 + j] - R[m, 1 + j], R[m, 18 + j])
    return e


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", default="survey,manoeuvre,survey_faults")
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    cfg = load_config()
    worst = 0.0
    for name in args.scenarios.split(","):
        out = simulate(name, seed=args.seed, duration_s=args.duration)
        samples = decode_events(cfg, out.events)
        w0 = time.perf_counter()
        pred, fused = predicted_rows(cfg, samples)
        wall = time.perf_counter() - w0
        r_d = cfg.sensors.depth.position_m
        e_f, e_p = (horizontal(*match(rows, out.truth, out.t0_s), out.t0_s, r_d) for rows in (fused, pred))
        print(f"\n== {name} (seed {args.seed}, {args.duration:.0f} s; {len(pred)} predicted, {len(fused)} fused "
              f"rows; {wall / max(1, len(fused)) * 1e6:.0f} us per conversion, filter and predictor) ==")
        print(f"{'quantity':10s}{'fused RMS':>11s}{'pred RMS':>11s}{'ratio':>7s}{'fused max':>11s}{'pred max':>11s}"
              f"{'ratio':>7s}")
        for q in QUANTITIES:
            f, p = e_f[q][0], e_p[q][0]
            ratio = rms(p) / rms(f) if rms(f) > 0 else float("nan")
            mratio = np.max(np.abs(p)) / np.max(np.abs(f))
            worst = max(worst, ratio)
            print(f"{q + ' ' + UNITS[q]:10s}{rms(f):>11.4f}{rms(p):>11.4f}{ratio:>7.2f}{np.max(np.abs(f)):>11.4f}"
                  f"{np.max(np.abs(p)):>11.4f}{mratio:>7.2f}")
    print(f"\nworst RMS ratio predicted / fused: {worst:.3f} (target <= {TARGET_RATIO:.2f}: "
          f"{'met' if worst <= TARGET_RATIO else 'NOT met'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
