"""Compile every numba kernel once (or load it from numba's cache) before the tests or the
gateway start, so that no service process compiles while it should be serving data.

    python -m tools.warm_kernels

The kernels (drivers/can_kernel.py, drivers/capture_kernel.py, ekf/kernels/,
ekf/conversion.py, ekf/sample_loop.py and the replay's CSV kernel) are cached by numba in
``__pycache__/numba-<hash of their sources>`` (gateway/contract/kernel_cache.py: a kernel inlines the
others, so a change to any of them starts a fresh cache). In a fresh clone nothing is
cached: the first use compiles for about a minute on this 2-core machine, and a service
process doing that at start-up misses its first seconds of data (the drivers' start-up test
saw it). Later runs load the cache in about 2 s. This replays the fault fixture, which passes through every decoder path and both
estimator modes, and runs a second of the simulator (the models' Python entries); ``scripts/test.sh`` and ``scripts/sim.sh`` call it.
"""
from __future__ import annotations

import logging
import sys
import tempfile
import time
from pathlib import Path

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "faults_20s"


def main() -> int:
    t0 = time.perf_counter()
    logging.disable(logging.WARNING)     # the fixture's injected faults are expected
    from gateway.contract.config import load_config
    from tools.replay import Replay, replay_files
    cfg = load_config()
    if (FIXTURE / "can.log").is_file():
        # To a file: the CSV's formatter (tools/replay.py) is a kernel too, called only when
        # rows are written; left cold, the first `kambara replay` would compile it (~5 s here).
        with tempfile.TemporaryDirectory() as d:
            s = replay_files(cfg, FIXTURE / "can.log", FIXTURE / "tcm2.log", Path(d) / "state.csv", progress=False)
        what = "the fault fixture"
    else:   # an install without the fixtures: the same scenario from the simulator
        from tools.replay import write_state_csv
        from tools.sim.run import simulate
        rep = Replay(cfg)
        rep.run_events(simulate("survey_faults", seed=1, duration_s=20.0).events)
        rep.finish()
        with tempfile.TemporaryDirectory() as d:
            write_state_csv(rep.rows, Path(d) / "state.csv")
        s, what = rep.summary(), "20 s of simulated survey_faults"
    # The models' Python API (ekf/dynamics.py, ekf/sensors.py) calls the model kernels
    # directly: a second of the simulator compiles (or loads) those entries for the --sim
    # services and the tools.
    from tools.sim.run import simulate
    simulate("survey", seed=1, duration_s=1.0)
    modes = sorted(s["estimator"]["time_in_mode_s"])
    print(f"kernels ready in {time.perf_counter() - t0:.1f} s ({what}, estimator modes {', '.join(modes)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
