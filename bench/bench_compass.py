"""Heading on magnetically disturbed simulator runs: the estimator beside the gyro with the
rest bias removed and the AHRS filters BROAD's anchors are (bench/ahrs_anchors.py), all fed
the same decoded samples of the same run.

    .venv/bin/python bench/bench_compass.py [--seeds 1-6] [--duration 300] [--jobs 2]

Per seed, four runs (the vehicle, noise, path and magnet drawn from the seed):

- magnet at start, swing: a hard iron of 10-30 uT in a random direction fixed to the TCM2
  from the first reading (a battery stowed beside the module at launch), on the manoeuvre,
  whose compass swing (heading steps) comes first, as docs/estimator.md asks of a dive;
- magnet at start, survey: the same on the survey, whose first turn comes after a 90 s leg.
  Until then an unknown hard iron and the heading cannot be told apart by any filter (the
  field's norm and dip need not change), so this row is scored on the sd's honesty (heading
  inside 2 sd), not against the anchors, which are handed the true start;
- magnet mid-dive: the survey, the magnet placed at 40 % of the run and left there;
- survey_faults: its 15 uT earth-fixed disturbance over 8 % of the run, among every other
  fault of tools/faults.py.

Heading error = truth - estimate, wrapped to +/-180 deg, RMS over the whole run after the
surface hold (the start beside a magnet is scored). The anchors start at the true attitude;
the estimator finds its own. Targets (the compass issue): on every run but the survey's start
beside a magnet, the estimator's heading RMS is below the gyro's with the rest bias removed and
below the best magnetometer AHRS's; on every run its heading is inside 2 sd >= 90 % of the time.
"""
from __future__ import annotations

import argparse
import logging
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.ahrs_anchors import MAG_AHRS, NAMES, anchor_headings  # noqa: E402
from bench.bench_estimator import rms, wrap180  # noqa: E402
from ekf.kernels.layout import ROW_EULER, ROW_SD_EULER  # noqa: E402
from ekf.quat import euler_from_quat  # noqa: E402
from gateway.contract.config import load_config  # noqa: E402
from tools.faults import Fault  # noqa: E402
from tools.replay import Replay, decode_events  # noqa: E402
from tools.sim.run import simulate  # noqa: E402
from tools.sim.scenarios import SURFACE_HOLD_S  # noqa: E402

KINDS = ("magnet at start, swing", "magnet at start, survey", "magnet mid-dive", "survey_faults")
UNSCORED = ("magnet at start, survey",)   # no turn before 90 s: coverage only


def magnet_ut(seed: int) -> list[float]:
    """10-30 uT in a direction uniform on the sphere, from the seed."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x3A6E]))
    d = rng.normal(size=3)
    return list(d / np.linalg.norm(d) * rng.uniform(10.0, 30.0))


def heading_errors(t, heading_deg, T, t_from_s) -> np.ndarray:
    """truth - heading (wrapped), deg, at the series' times from t_from_s on."""
    yaw_true = np.unwrap([euler_from_quat(q)[2] for q in T[:, 4:8]])
    keep = t >= t_from_s
    return wrap180(np.degrees(np.interp(t[keep], T[:, 0], yaw_true)) - heading_deg[keep])


def one(job) -> tuple:
    kind, seed, duration_s = job
    logging.disable(logging.WARNING)
    cfg = load_config()
    if kind == "survey_faults":
        out = simulate("survey_faults", seed=seed, duration_s=duration_s)
    else:
        at = 0.4 * duration_s if kind == "magnet mid-dive" else 0.0
        out = simulate("manoeuvre" if kind.endswith("swing") else "survey", seed=seed, duration_s=duration_s,
                       extra_faults=[Fault("magnet", at, duration_s, {"field_body_ut": magnet_ut(seed)})])
    T = np.asarray(out.truth)
    t_from = out.t0_s + SURFACE_HOLD_S
    rep = Replay(cfg)
    rep.run_events(out.events)
    R = np.asarray(rep.rows)
    e = heading_errors(R[:, 0], np.degrees(R[:, ROW_EULER + 2]), T, t_from)
    sd = np.degrees(R[R[:, 0] >= t_from, ROW_SD_EULER + 2])
    scores = {"kambara": rms(e), "inside_2sd": float(np.mean(np.abs(e) <= 2.0 * sd))}
    anchors = anchor_headings(decode_events(cfg, out.events), T[0, 4:8], t_from, cfg.site.declination_deg,
                              cfg.site.inclination_deg)
    scores.update({k: rms(heading_errors(t, h, T, t_from)) for k, (t, h) in anchors.items()})
    guard = rep.summary()["estimator"].get("compass", {})
    return kind, seed, scores, guard


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="1-6", help="a range a-b or a list a,b,c")
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args(argv)
    seeds = (list(range(int(a.seeds.split("-")[0]), int(a.seeds.split("-")[1]) + 1)) if "-" in a.seeds
             else [int(s) for s in a.seeds.split(",")])
    jobs = [(k, s, a.duration) for k in KINDS for s in seeds]
    with ProcessPoolExecutor(a.jobs) as ex:
        results = list(ex.map(one, jobs))
    cols = ["kambara", "gyro_restbias", *MAG_AHRS]
    print(f"\nheading RMS, deg ({a.duration:.0f} s runs; the anchors: {', '.join(NAMES[c] for c in cols[1:])})")
    print(f"{'run':<28}" + "".join(f"{c:>14}" for c in cols) + f"{'in 2 sd':>9}   verdict; compass guard")
    ok = 0
    for kind, seed, sc, guard in results:
        honest = sc["inside_2sd"] >= 0.90
        beats = sc["kambara"] < sc["gyro_restbias"] and sc["kambara"] < min(sc[c] for c in MAG_AHRS)
        good = honest and (beats or kind in UNSCORED)
        ok += good
        held = sum(v for k, v in guard.items() if k.startswith("disturbed_"))
        verdict = "ok" if good else ("MISS (sd)" if not honest else "MISS")
        print(f"{kind + ' ' + str(seed):<28}" + "".join(f"{sc[c]:>14.2f}" for c in cols) + f"{sc['inside_2sd']:>9.3f}"
              + f"   {verdict}{' (coverage only)' if kind in UNSCORED else ''}; {held} held out, "
              f"{guard.get('relearns', 0)} relearns")
    for kind in KINDS:
        rows = [sc for k, _, sc, _ in results if k == kind]
        print(f"{kind + ' median':<28}" + "".join(f"{np.median([r[c] for r in rows]):>14.2f}" for c in cols)
              + f"{np.median([r['inside_2sd'] for r in rows]):>9.3f}")
    print(f"\ntargets met on {ok} of {len(results)} runs (below the gyro with the rest bias and the best AHRS,"
          f" but on {', '.join(UNSCORED)}; heading inside 2 sd >= 0.90 on all)")
    return 0 if ok == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
