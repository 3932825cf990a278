"""Simulator speed: a 60 s survey (and the faulty survey) written to a temporary directory,
as `kambara sim` does. Prints simulated seconds per wall second (and per CPU second, which
is what the simulator costs when the machine is shared) and the ratio to the 20x target.

    .venv/bin/python bench/bench_sim.py [--duration 60] [--repeat 3]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from gateway.contract.config import load_config
from tools.sim.cli import write_outputs
from tools.sim.run import Simulation

TARGET_X = 20.0


def measure(scenario: str, duration_s: float, cfg) -> tuple[float, float]:
    with tempfile.TemporaryDirectory() as d:
        sim = Simulation(scenario, 1, duration_s, cfg)
        w0, c0 = time.perf_counter(), time.process_time()
        write_outputs(sim, Path(d))
        return time.perf_counter() - w0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    cfg = load_config()
    for scenario in ("survey", "survey_faults"):
        best_wall, best_cpu = min(measure(scenario, args.duration, cfg) for _ in range(args.repeat))
        x_wall, x_cpu = args.duration / best_wall, args.duration / best_cpu
        print(f"{scenario:14s} {args.duration:.0f} s simulated: wall {best_wall:.2f} s -> {x_wall:.1f} sim-s per wall-s "
              f"(ratio vs {TARGET_X:.0f}x: {x_wall / TARGET_X:.2f}); CPU {best_cpu:.2f} s -> {x_cpu:.1f}x "
              f"(ratio {x_cpu / TARGET_X:.2f})")


if __name__ == "__main__":
    main()
