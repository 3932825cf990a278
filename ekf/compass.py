"""The compass guard: a magnetometer reading is fused only when it looks like the site field.

A magnet or a battery near the TCM2 adds a field the hard-iron state b_m does not hold; fused
as it is, it turns the heading. Each reading B_m is checked, with the filter's hard iron and
attitude, against what the site field must look like:

- its norm: | |B_m - b_m| / |B_I| - 1 | <= ``mag_norm_tolerance``;
- its dip, the angle below the horizontal: asin((B_m - b_m) . k / |B_m - b_m|), k = R^T e_z
  the filter's down in {B}, within ``mag_dip_tolerance_deg`` of the site's inclination;
- its innovation against the gyro-propagated state: the filter's chi-square gate.

A reading that fails one is not fused (counted per reason): the heading runs on the gyro,
its sd growing as the gyro's errors integrate. When the disturbance lasts
(``mag_relearn_after_s`` with at least three readings in four failing), the field is taken as
a new hard iron fixed to the vehicle: b_m's covariance is re-opened to
``mag_relearn_sd_ut`` (cross terms cleared, the estimate kept) and every reading is fused
again, the gate still on. A disturbance met mid-dive (``hold_heading``) is learned against the
gyro's heading: the readings correct b_m alone (a Schmidt update: the attitude keeps its
estimate and its growing sd, and b_m's covariance carries the heading's uncertainty), so a
field that is not a hard iron cannot turn the heading while it is being learned. A start
beside a magnet has no heading to hold: b_m and the heading are learned together, which b_m's
linear form makes safe, each turn separating the two. Once b_m's largest sd is under
``mag_relearned_sd_ut`` the checks resume and the field is fused whole; against a held heading
the vehicle must also have turned by ``mag_relearn_turn_deg`` first, since before a turn a
field fixed to the earth fits a hard iron as well, and a reading the gate refuses meanwhile
starts the learning again from the wide prior. A field fixed to the
earth instead (a steel hull alongside) fits the same hard-iron form as long as the vehicle
holds its heading, and fails the gate when it turns.

The site field itself can be taken from the first readings (``site_field_from_start_s``
> 0): their mean norm and dip replace the configured ones when within
``site_field_start_tolerance`` (relative norm; dip within 5 times the dip tolerance), so a
rig whose local field differs from the surveyed one still checks and fuses against the right
field; a start inside a disturbance keeps the configured field.
"""
from __future__ import annotations

import math
from collections import Counter, deque

import numpy as np

from ekf.kernels import updates as upd

OK, DISTURBED, RELEARNING = "ok", "disturbed", "relearning"
STATES = (OK, DISTURBED, RELEARNING)
_FAILED = {upd.FIELD_FITS: "", upd.FIELD_NORM: "norm", upd.FIELD_DIP: "dip"}


class CompassGuard:
    """The checks and the state (``OK``, ``DISTURBED``, ``RELEARNING``) of the magnetometer."""

    def __init__(self, est, field_ned_ut):
        self.norm_tol = est.mag_norm_tolerance
        self.dip_tol_rad = math.radians(est.mag_dip_tolerance_deg)
        self.relearn_after_s = est.mag_relearn_after_s
        self.relearn_sd_ut = est.mag_relearn_sd_ut
        self.relearned_sd_ut = est.mag_relearned_sd_ut
        self.relearn_turn_rad = math.radians(est.mag_relearn_turn_deg)
        self.start_s = est.site_field_from_start_s
        self.start_tol = est.site_field_start_tolerance
        self.set_field(np.asarray(field_ned_ut, dtype=float))
        self.state = OK
        self.hold_heading = False            # re-learning against the gyro's heading (mid-dive)
        self._yaw0: float | None = None      # ... the heading it started at
        self._turned_rad = 0.0               # ... and the largest turn from it since
        self.counts: Counter = Counter()     # disturbed_<reason>, relearns, site_field_learned
        self._recent: deque = deque()        # (t, failed) over the last relearn_after_s
        self._start: list = []               # (norm, dip) of the first readings
        self._t_first: float | None = None

    def set_field(self, field_ned_ut: np.ndarray) -> None:
        self.field_ned_ut = field_ned_ut
        self.norm_ut = float(np.linalg.norm(field_ned_ut))
        self.dip_rad = math.asin(field_ned_ut[2] / self.norm_ut)

    @staticmethod
    def norm_and_dip(field_body_ut, hard_iron_ut, down_body) -> tuple[float, float]:
        """|B_m - b_m| and its dip (ekf/kernels/updates.py field_norm_and_dip)."""
        b = (np.asarray(field_body_ut, dtype=float) - hard_iron_ut).tolist()
        return upd.field_norm_and_dip(*b, *np.asarray(down_body, dtype=float).tolist())

    def site(self) -> tuple[float, float, float, float]:
        """The site field's norm (uT) and dip (rad), and their tolerances: what :meth:`check`
        compares with (the sample loop takes them too, ekf/sample_loop.py release_tcm2)."""
        return self.norm_ut, self.dip_rad, self.norm_tol, self.dip_tol_rad

    def check(self, field_body_ut, hard_iron_ut, down_body) -> str:
        """'' when the reading looks like the site field, else the failed check's name
        (ekf/kernels/updates.py field_check)."""
        b = (np.asarray(field_body_ut, dtype=float) - hard_iron_ut).tolist()
        return _FAILED[upd.field_check(*b, *np.asarray(down_body, dtype=float).tolist(), *self.site())]

    @property
    def learning_site_field(self) -> bool:
        """Still collecting the first readings for the site field (:meth:`learn_start`)."""
        return self.start_s > 0.0 and self._start is not None

    def learn_start(self, t: float, field_body_ut, hard_iron_ut, down_body) -> np.ndarray | None:
        """Collect the first readings; at ``site_field_from_start_s`` the site field (NED) their
        mean norm and dip give, declination kept, or None (not learning, not yet, refused)."""
        if self.start_s <= 0.0 or self._start is None:
            return None
        self._t_first = t if self._t_first is None else self._t_first
        self._start.append(self.norm_and_dip(field_body_ut, hard_iron_ut, down_body))
        if t - self._t_first < self.start_s:
            return None
        n, dip = np.mean(np.array(self._start), axis=0)
        self._start = None
        if abs(n / self.norm_ut - 1.0) > self.start_tol or abs(dip - self.dip_rad) > 5.0 * self.dip_tol_rad:
            self.counts["site_field_refused"] += 1
            return None
        h = self.field_ned_ut[:2] / max(float(np.linalg.norm(self.field_ned_ut[:2])), 1e-12)
        self.set_field(np.array([n * math.cos(dip) * h[0], n * math.cos(dip) * h[1], n * math.sin(dip)]))
        self.counts["site_field_learned"] += 1
        return self.field_ned_ut

    def outcome(self, t: float, failed: str) -> bool:
        """Record a checked reading's outcome (``failed``: '' or the check's name); True when
        the disturbance has lasted long enough to re-learn the hard iron."""
        if failed:
            self.counts[f"disturbed_{failed}"] += 1
        self.state = DISTURBED if failed else OK
        rec = self._recent
        rec.append((t, bool(failed)))
        while rec and t - rec[0][0] > self.relearn_after_s:
            rec.popleft()
        span = t - rec[0][0]
        bad = sum(f for _, f in rec)
        if failed and span >= 0.9 * self.relearn_after_s and bad >= 0.75 * len(rec):
            rec.clear()
            self.state = RELEARNING
            self.hold_heading = True
            self.restart_relearning()
            self.counts["relearns"] += 1
            return True
        return False

    def passed(self, t: float) -> None:
        """:meth:`outcome` of a reading that passed every check (the sample loop's, which
        fuses only while the state is OK): it stays OK."""
        rec = self._recent
        rec.append((t, False))
        while rec and t - rec[0][0] > self.relearn_after_s:
            rec.popleft()

    def start_relearning(self, failed: str) -> None:
        """Re-learn at once (the first reading already fails): counted like a lasting one."""
        self.counts[f"disturbed_{failed}"] += 1
        self.counts["relearns"] += 1
        self._recent.clear()
        self.state = RELEARNING
        self.hold_heading = False

    def restart_relearning(self) -> None:
        """Learning b_m from its wide prior again (the caller re-opens it): the turn counts
        from here."""
        self._yaw0, self._turned_rad = None, 0.0

    def relearned(self, hard_iron_sd_ut: float, yaw_rad: float = 0.0) -> bool:
        """While re-learning: True (and back to OK) once b_m's largest sd is small enough and,
        against a held heading, the vehicle has turned by ``mag_relearn_turn_deg``."""
        if self.hold_heading:
            self._yaw0 = yaw_rad if self._yaw0 is None else self._yaw0
            turn = abs((yaw_rad - self._yaw0 + math.pi) % (2.0 * math.pi) - math.pi)
            self._turned_rad = max(self._turned_rad, turn)
            if self._turned_rad < self.relearn_turn_rad:
                return False
        if hard_iron_sd_ut < self.relearned_sd_ut:
            self.state = OK
            return True
        return False

    def reset(self) -> None:
        self.state = OK
        self._recent.clear()
