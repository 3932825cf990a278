"""Simulator speed: a 60 s survey (and the faulty survey) written to a temporary directory,
as `kambara sim` does. Prints simulated seconds per wall second and per CPU second (what
the simulator costs when the machine is shared) and the ratio to the 20x target, for this
tree and, with ``--baseline-tree``, beside a baseline checkout timed in the same way.

    .venv/bin/python bench/bench_sim.py [--duration 60] [--repeat 3] [--baseline-tree DIR]

Each tree runs in its own interpreter (PYTHONPATH=tree, the same python), its kernels warmed
first (``python -m tools.warm_kernels`` there), the modules imported before the clock starts;
best of ``--repeat`` (the machine is shared: the best run is the simulator's own cost).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TARGET_X = 20.0
SCENARIOS = ("survey", "survey_faults")

# Run in the tree's interpreter: {scenario: [(wall s, CPU s) per repeat]} as JSON.
_MEASURE = """
import json, sys, tempfile, time
from pathlib import Path
from gateway.contract.config import load_config
from tools.sim.cli import write_outputs
from tools.sim.run import Simulation
duration, repeat, scenarios = float(sys.argv[1]), int(sys.argv[2]), sys.argv[3].split(",")
cfg = load_config()
out = {}
for scenario in scenarios:
    out[scenario] = []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as d:
            sim = Simulation(scenario, 1, duration, cfg)
            w0, c0 = time.perf_counter(), time.process_time()
            write_outputs(sim, Path(d))
            out[scenario].append((time.perf_counter() - w0, time.process_time() - c0))
print(json.dumps(out))
"""


def measure(tree: Path, duration_s: float, repeat: int) -> dict[str, tuple[float, float]]:
    """scenario -> (best wall s, best CPU s) of ``tree``'s simulator."""
    r = subprocess.run([sys.executable, "-c", _MEASURE, str(duration_s), str(repeat), ",".join(SCENARIOS)],
                       cwd=tree, env={**os.environ, "PYTHONPATH": str(tree)}, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"the simulator in {tree} failed:\n{r.stderr[-2000:]}")
    runs = json.loads(r.stdout.strip().splitlines()[-1])
    return {sc: (min(w for w, _ in v), min(c for _, c in v)) for sc, v in runs.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--baseline-tree", type=Path, help="a checkout of the design before, its kernels warmed")
    args = ap.parse_args()
    trees = {"baseline": args.baseline_tree.resolve()} if args.baseline_tree else {}
    trees["new"] = REPO
    res = {label: measure(tree, args.duration, args.repeat) for label, tree in trees.items()}
    print(f"{args.duration:.0f} s simulated, sim-s per second (best of {args.repeat}); target >= {TARGET_X:.0f}x")
    print(f"{'':22s}" + "".join(f"{label + ' wall':>15s}{label + ' CPU':>15s}" for label in trees) + "   ratio (new CPU)")
    for sc in SCENARIOS:
        line = f"{sc:22s}"
        for label in trees:
            wall, cpu = res[label][sc]
            line += f"{args.duration / wall:14.1f}x{args.duration / cpu:14.1f}x"
        x_cpu = args.duration / res["new"][sc][1]
        print(line + f"   {x_cpu / TARGET_X:.2f}")


if __name__ == "__main__":
    main()
