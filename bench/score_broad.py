"""Score ``kambara replay --config fixtures/broad-rig.toml`` on the BROAD trials in
../shared/data/broad against the attitude filters of each trial's anchors.json.

Scoring exactly as that README says (BROAD's own evaluation): q_err = q_est (x) q_truth^-1
(earth frame); total error 2 acos|w|, heading 2 atan(|z|/|w|), inclination
2 acos(sqrt(w^2 + z^2)); RMS over the samples inside meta.json's movement.intervals_s; no
heading offset removed. Estimates are matched to truth rows by conversion index
(both are sampled at t0 + k / rate_hz).

    .venv/bin/python bench/score_broad.py [--trial 05] [--until S] [--cli]

--cli runs the installed ``kambara replay`` command in a subprocess (what a user runs);
the default calls the same code in-process.
"""
from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
BROAD = REPO.parent / "shared" / "data" / "broad"
FIXTURE = REPO / "fixtures" / "broad-rig.toml"
MAG_AHRS = ("madgwick_marg", "mahony", "ekf", "fusion")
ANCHOR_NAMES = {"gyro_restbias": "gyro integration, bias from the first rest",
                "madgwick_marg": "Madgwick (ahrs, with magnetometer)", "mahony": "Mahony (ahrs)",
                "ekf": "EKF (ahrs)", "fusion": "Fusion (imufusion, x-io)", "tcm2_raw": "the TCM2's own angles",
                "gyro": "gyro integration, no bias", "madgwick_imu": "Madgwick (ahrs, no magnetometer)"}


def trials() -> list[Path]:
    return sorted(p for p in BROAD.iterdir() if p.is_dir()) if BROAD.is_dir() else []


def _qmul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    pw, px, py, pz = p.T
    qw, qx, qy, qz = q.T
    return np.stack([pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw], -1)


def load_state_csv(path) -> tuple[np.ndarray, np.ndarray]:
    """(t, q wxyz) from a replay state.csv."""
    a = np.loadtxt(path, delimiter=",", skiprows=1, usecols=(0, 4, 5, 6, 7))
    return a[:, 0], a[:, 1:5]


def score(t_est: np.ndarray, q_est: np.ndarray, trial: Path, until_s: float | None = None) -> dict:
    """BROAD's attitude errors (deg RMS) over the movement intervals (up to ``until_s`` from t0)."""
    meta = json.loads((trial / "meta.json").read_text())
    with open(trial / "truth.csv") as f:
        rd = csv.reader(f)
        head = next(rd)
        tr = np.array([[float(v) for v in r] for r in rd])
    col = {k: i for i, k in enumerate(head)}
    t0, rate = meta["t0_epoch_s"], meta["rate_hz"]
    k_tr = np.round((tr[:, col["t"]] - t0) * rate).astype(np.int64)
    k_es = np.round((t_est - t0) * rate).astype(np.int64)
    pos = {k: i for i, k in enumerate(k_es)}
    pairs = [(i, pos[k]) for i, k in enumerate(k_tr) if k in pos]
    it = np.array([a for a, _ in pairs], dtype=int)
    ie = np.array([b for _, b in pairs], dtype=int)
    tt = tr[it, col["t"]]
    mask = np.zeros(len(it), dtype=bool)
    for a, b in meta["movement"]["intervals_s"]:
        if until_s is not None:
            b = min(b, t0 + until_s)
        mask |= (tt >= a) & (tt <= b)
    if not mask.any():
        raise ValueError(f"{trial.name}: no scored samples (until {until_s})")
    qt = tr[it[mask]][:, [col["qw"], col["qx"], col["qy"], col["qz"]]] * np.array([1.0, -1.0, -1.0, -1.0])
    e = _qmul(q_est[ie[mask]], qt)
    w, z = np.abs(e[:, 0]), np.abs(e[:, 3])
    total = 2 * np.arccos(np.clip(w, 0.0, 1.0))
    heading = 2 * np.arctan2(z, w)
    incl = 2 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + e[:, 3] ** 2), 0.0, 1.0))
    rms = lambda a: float(np.degrees(np.sqrt(np.mean(a * a))))
    return {"total_rmse_deg": rms(total), "heading_rmse_deg": rms(heading), "inclination_rmse_deg": rms(incl),
            "samples": int(mask.sum())}


def replay_trial(trial: Path, until_s: float | None = None, cli: bool = False, out_dir=None) -> tuple[dict, dict]:
    """Run the replay on one trial (optionally only its first ``until_s`` seconds); (score, summary)."""
    out_dir = Path(out_dir or tempfile.mkdtemp(prefix="broad-"))
    can_log, tcm2_log = trial / "can.log", trial / "tcm2.log"
    if until_s is not None:
        can_log, tcm2_log = _slice(can_log, out_dir, until_s), _slice(tcm2_log, out_dir, until_s)
    out = out_dir / f"{trial.name}.state.csv"
    if cli:
        exe = Path(sys.executable).with_name("kambara")
        sj = out_dir / f"{trial.name}.summary.json"
        subprocess.run([str(exe), "replay", "--config", str(FIXTURE), "--can", str(can_log), "--tcm2", str(tcm2_log),
                        "--out", str(out), "--summary", str(sj), "--no-progress"], check=True, stdout=subprocess.DEVNULL)
        summary = json.loads(sj.read_text())
    else:
        from gateway.contract.config import load_config
        from tools.replay import replay_files
        summary = replay_files(load_config(FIXTURE), can_log, tcm2_log, out, progress=False)
    t, q = load_state_csv(out)
    return score(t, q, trial, until_s), summary


def _slice(path: Path, out_dir: Path, until_s: float) -> Path:
    """The first ``until_s`` seconds of a capture (by its timestamps), for fast tests."""
    out = out_dir / f"{path.parent.name}.{path.name}"
    lines = path.read_text(encoding="latin-1").splitlines(keepends=True)
    t0 = float(lines[0][1:lines[0].index(")")])
    keep = [ln for ln in lines if float(ln[1:ln.index(")")]) - t0 <= until_s + 0.05]
    out.write_text("".join(keep), encoding="latin-1")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trial", default=None, help="trial name prefix (default: all)")
    ap.add_argument("--until", type=float, default=None, help="score only the first S seconds")
    ap.add_argument("--cli", action="store_true", help="run the kambara replay command in a subprocess")
    a = ap.parse_args()
    ts = [t for t in trials() if a.trial is None or t.name.startswith(a.trial)]
    if not ts:
        print(f"no BROAD trials under {BROAD}")
        return 1
    results = {}
    for trial in ts:
        sc, summ = replay_trial(trial, a.until, a.cli)
        results[trial.name] = (sc, summ, json.loads((trial / "anchors.json").read_text()))
    names = [t.name for t in ts]
    print("BROAD total / heading / inclination RMSE, deg (movement intervals only)")
    print(f"{'filter':44s}" + "".join(f"{n[:28]:>30s}" for n in names))
    fmt = lambda d: f"{d['total_rmse_deg']:6.2f} /{d['heading_rmse_deg']:6.2f} /{d['inclination_rmse_deg']:6.2f}"
    print(f"{'kambara replay --config fixtures/broad-rig.toml':44s}" + "".join(f"{fmt(results[n][0]):>30s}" for n in names))
    keys = list(results[names[0]][2])
    for k in keys:
        print(f"{ANCHOR_NAMES.get(k, k):44s}" + "".join(f"{fmt(results[n][2][k]):>30s}" for n in names))
    ok = True
    for n in names:
        sc, summ, anchors = results[n]
        best = min(anchors.items(), key=lambda kv: kv[1]["total_rmse_deg"])
        beats = all(sc["total_rmse_deg"] < v["total_rmse_deg"] for v in anchors.values())
        ok &= beats
        print(f"{n}: total {sc['total_rmse_deg']:.3f} deg vs best anchor {best[0]} {best[1]['total_rmse_deg']:.3f}"
              f" -> {'beats every anchor' if beats else 'DOES NOT beat every anchor'};"
              f" replay {summ['speed_x_real_time']}x real time")
        # The compass's promise: heading never worse than the gyro with the rest bias removed,
        # and better than the best AHRS (the anchors that fuse a magnetometer).
        gyro = anchors["gyro_restbias"]["heading_rmse_deg"]
        ahrs = min(v["heading_rmse_deg"] for k, v in anchors.items() if k in MAG_AHRS)
        h_ok = sc["heading_rmse_deg"] < min(gyro, ahrs)
        ok &= h_ok
        guard = summ["estimator"].get("compass", {})
        held = sum(v for k, v in guard.items() if k.startswith("disturbed_"))
        print(f"{'':4s}heading {sc['heading_rmse_deg']:.2f} deg vs gyro (rest bias) {gyro:.2f}, best AHRS {ahrs:.2f}"
              f" -> {'ok' if h_ok else 'MISS'}; compass: {held} readings held out, "
              f"{guard.get('relearns', 0)} hard-iron relearns")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
