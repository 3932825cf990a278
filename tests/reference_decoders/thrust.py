"""THRUST_CMD -> the five thruster forces through the static thrust model (ICD section 1,
gateway.contract.icd.thrust_from_demand). Pure: frames in, samples out.

- Demands t1..t5 in percent, -100..100; a frame with any demand outside is rejected whole
  (``thrust_out_of_range``) and not published: half a command is not a command.
- flags bit0 enabled, bit1 emergency stop: disabled or stopped gives zero force whatever
  t1..t5 say (the demands are still reported as sent). Other flag bits are counted.
- Sample time is the receive time (the motion controller's command time; no latency is
  configured for it). seq gaps are counted (``thrust_gaps``), wrap included.
"""
from __future__ import annotations

import numpy as np

from gateway.contract import icd
from drivers.base import Counters
from gateway.contract.config import Config
from gateway.contract.schema import ThrustSample


class ThrustDecoder:
    def __init__(self, cfg: Config, counters: Counters):
        self.th = cfg.thrusters
        self.c = counters
        self._last_seq: int | None = None

    def add(self, demands_pct: list[int], seq: int, flags: int, t: float) -> ThrustSample | None:
        bad = [d for d in demands_pct if not icd.THRUST_PCT_MIN <= d <= icd.THRUST_PCT_MAX]
        if bad:
            self.c.reject("thrust_out_of_range", f"THRUST_CMD seq {seq} demands {demands_pct}")
            return None
        if self._last_seq is not None:
            d = (seq - self._last_seq) % icd.SEQ_MODULO
            if 1 < d < icd.SEQ_MODULO // 2:
                self.c.inc("thrust_gaps", d - 1)
        self._last_seq = seq
        enabled = bool(flags & icd.FLAG_ENABLED)
        estop = bool(flags & icd.FLAG_ESTOP)
        if flags & ~(icd.FLAG_ENABLED | icd.FLAG_ESTOP):
            self.c.inc("thrust_unknown_flag_bits")
        if enabled and not estop:
            force = icd.thrust_from_demand(np.asarray(demands_pct, dtype=float) / 100.0, self.th)
        else:
            force = np.zeros(len(demands_pct))
        self.c.inc("thrust_samples")
        return ThrustSample(t_s=t, seq=seq, demand_pct=[int(d) for d in demands_pct],
                            force_n=[float(f) + 0.0 for f in force], enabled=enabled, emergency_stop=estop)
