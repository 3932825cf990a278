"""The estimator's state on disk, so that a restarted estimator (a crash, a hang, a new
process after an update) carries on where it stopped instead of at the origin.

    save(est, path)                 # every service.checkpoint_s, atomically
    ck, why = load(path, now_s)     # None and the reason when there is nothing to resume
    resume(est, ck, cfg)            # once, right after the new filter's first start

What is kept: position, heading and the parameter states (biases, thrust gains, depth zero,
soft iron) with their covariance. What is not: velocity and rates (unknown after a gap: the
start's own values and sds), roll and pitch (gravity gives them again at once). The
position's sd grows by a speed bound times the gap (the last speed plus the start's velocity
sd), the heading's by the last yaw rate plus a turn rate bound. The restart counts as a reset.
"""
from __future__ import annotations

import io
import json
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

TURN_RATE_BOUND_RAD_S = 0.05   # a turn the vehicle may have made while no estimator watched
FIRST_PARAMETER_X, FIRST_PARAMETER_P = 14, 13   # ekf/state.py: parameters after the 14 (13 error) states


@dataclass
class Checkpoint:
    t_s: float              # sensor time of the state
    xn: np.ndarray
    P: np.ndarray
    yaw_rad: float
    yaw_sd_rad: float
    resets: int


def save(est, path: str | Path) -> bool:
    """The estimator's state to ``path`` (written whole or not at all); False before a start."""
    data = encode(est)
    if data is None:
        return False
    write(data, path)
    return True


def encode(est) -> bytes | None:
    """The checkpoint's bytes (an .npz), None before a start: cheap, for the thread that owns
    the estimator; :func:`write` (the disk and its fsync) may run in another."""
    ekf = est.ekf
    if not est.initialised or not est.heading_known or ekf.t is None:
        return None
    meta = {"t_s": float(ekf.t), "yaw_rad": float(ekf.euler_rad()[2]),
            "yaw_sd_rad": ekf.heading_sd_rad(), "resets": est._counts.resets}
    buf = io.BytesIO()
    np.savez(buf, xn=ekf.xn, P=ekf.P, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))
    return buf.getvalue()


def write(data: bytes, path: str | Path) -> None:
    """:func:`encode`'s bytes to ``path`` atomically (a temporary file, fsynced, renamed)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load(path: str | Path, now_s: float, max_age_s: float) -> tuple[Checkpoint | None, str]:
    """The checkpoint at ``path`` if there is one fit to resume from at sensor time ``now_s``."""
    try:
        with np.load(path) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            ck = Checkpoint(meta["t_s"], z["xn"].copy(), z["P"].copy(), meta["yaw_rad"], meta["yaw_sd_rad"],
                            int(meta["resets"]))
    except FileNotFoundError:
        return None, f"no checkpoint at {path}"
    except (OSError, ValueError, KeyError) as e:   # a cut or foreign file: start afresh
        return None, f"checkpoint {path} unreadable ({e})"
    age = now_s - ck.t_s
    if not 0.0 <= age <= max_age_s:
        return None, f"checkpoint {path} is {age:.1f} s old (resumed up to {max_age_s:.0f} s)"
    if not (np.isfinite(ck.xn).all() and np.isfinite(ck.P).all()):
        return None, f"checkpoint {path} is not finite"
    return ck, ""


def resume(est, ck: Checkpoint, cfg) -> str:
    """Carry ``ck`` into an estimator that has just started from its first conversion."""
    ekf = est.ekf
    if ck.xn.shape != ekf.xn.shape or ck.P.shape != ekf.P.shape:
        return f"checkpoint of another filter layout ({len(ck.xn)} states, this one {len(ekf.xn)})"
    gap = max(0.0, float(ekf.t) - ck.t_s)
    P = ekf.P.copy()
    kx, kp = FIRST_PARAMETER_X, FIRST_PARAMETER_P
    ekf.xn[kx:] = ck.xn[kx:]
    P[kp:, :] = 0.0
    P[:, kp:] = 0.0
    P[kp:, kp:] = ck.P[kp:, kp:]
    speed = float(np.linalg.norm(ck.xn[0:3])) + cfg.estimator.initial_velocity_sd_m_s
    ekf.xn[6:9] = ck.xn[6:9]
    P[6:9, :] = 0.0
    P[:, 6:9] = 0.0
    P[6:9, 6:9] = ck.P[6:9, 6:9] + (speed * gap) ** 2 * np.eye(3)
    ekf.P = P
    turn = abs(float(ck.xn[5])) + TURN_RATE_BOUND_RAD_S
    ekf.set_heading(ck.yaw_rad, math.hypot(ck.yaw_sd_rad, turn * gap))
    est.heading_known = True
    from ekf import conversion as cv
    est._held[cv.HELD_SD_AGE] = est._conf[cv.CONF_SD_EVERY]   # the next row's Euler sds computed afresh, not the start's
    est._counts.resets = ck.resets + 1
    why = f"resumed from the checkpoint after a {gap:.2f} s gap"
    est._counts.last_reset_reason = why
    return why
