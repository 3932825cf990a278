"""``kambara sim --scenario NAME --seed N --duration S --out DIR``: run the simulated Kambara and
write DIR/can.log (candump -l), DIR/tcm2.log (serial capture), DIR/truth.csv (ICD section 4),
DIR/faults.json (the fault log and exact counts) and DIR/truth_params.json (the perturbed
truth: vehicle, thrusters, sensor errors). Deterministic for a seed: the same command gives
byte-identical files. Events are written as they are simulated (memory stays flat).
"""
from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

from gateway.contract.config import finite_float
from gateway.contract.config import load_config
from tools.captures import can_log_line, serial_log_line, truth_row_text, TRUTH_COLUMNS
from tools.faults import plan_from_json
from tools.sim.run import T0_S, Simulation
from tools.sim.scenarios import SCENARIOS
from tools.sim.truth import Perturbation

log = logging.getLogger("kambara.sim")


def add_arguments(p) -> None:
    p.add_argument("--scenario", required=True, choices=sorted(SCENARIOS), help="what the vehicle does")
    p.add_argument("--seed", type=int, default=0, help="random seed (vehicle perturbation, noise, faults)")
    p.add_argument("--duration", type=finite_float, default=60.0, help="simulated seconds")
    p.add_argument("--out", required=True, type=Path, help="output directory (created)")
    p.add_argument("--config", default=None, help="vehicle configuration file (default: the nominal Kambara)")
    p.add_argument("--truth-rate", type=finite_float, default=100.0, help="truth.csv rows per second (divides 500)")
    p.add_argument("--faults", type=Path, default=None,
                   help="JSON list of extra faults {kind, t_s, duration_s, params} added to the scenario's")
    p.add_argument("--disable", action="append", default=[], metavar="KIND",
                   help="switch a fault kind of the scenario off (repeatable), e.g. --disable can_drop")
    p.add_argument("--no-perturb", action="store_true", help="truth = configuration exactly (no seeded errors)")
    p.add_argument("--t0", type=finite_float, default=T0_S, help="capture clock at the start, s")


def write_outputs(sim: Simulation, out: Path) -> dict:
    """Run ``sim`` and write its files into ``out``; returns the faults.json content."""
    out.mkdir(parents=True, exist_ok=True)
    sim.keep_truth = False
    with open(out / "can.log", "w", encoding="ascii", newline="\n") as fc, \
            open(out / "tcm2.log", "w", encoding="ascii", newline="\n") as fs, \
            open(out / "truth.csv", "w", encoding="ascii", newline="\n") as ft:
        ft.write(",".join(TRUTH_COLUMNS) + "\n")
        sim.on_truth = lambda row: ft.write(truth_row_text(row) + "\n")
        for ev in sim.events():
            if ev[0] == "can":
                fc.write(can_log_line(ev[2]) + "\n")
            else:
                fs.write(serial_log_line(ev[1], ev[3]) + "\n")
    doc = {"scenario": sim.scenario.name, "seed": sim.seed, "duration_s": sim.duration_s, "t0_s": sim.t0_s,
           "description": sim.scenario.description, "log": sim.injector.sorted_log(), "counts": sim.counts}
    (out / "faults.json").write_text(json.dumps(doc, indent=1) + "\n", encoding="ascii")
    (out / "truth_params.json").write_text(json.dumps(sim.params.summary(), indent=1) + "\n", encoding="ascii")
    return doc


def run(args) -> int:
    if args.scenario == "arm_rig":  # the kinematic rig writes poses.csv too
        from tools.sim.arm_rig import run_cli
        return run_cli(args)
    cfg = load_config(args.config)
    try:
        extra = plan_from_json(json.loads(args.faults.read_text())) if args.faults else None
        sim = Simulation(args.scenario, args.seed, args.duration, cfg, t0_s=args.t0, truth_rate_hz=args.truth_rate,
                         perturbation=Perturbation.none() if args.no_perturb else None, extra_faults=extra,
                         disabled_kinds=tuple(args.disable))
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"kambara sim: {e}", file=sys.stderr)
        return 2
    t = time.perf_counter()
    write_outputs(sim, args.out)
    wall = time.perf_counter() - t
    log.info("%s seed %d: %.1f s simulated in %.2f s (%.1fx real time) -> %s", args.scenario, args.seed,
             args.duration, wall, args.duration / wall if wall > 0 else float("inf"), args.out)
    return 0
