"""THRUST_CMD -> the five thruster forces through the static thrust model (ICD section 1,
gateway.contract.icd.thrust_from_demand). Pure: frames in, samples out. Runs compiled in
drivers/can_kernel.py (the thrust section); this module sets its parameters and turns its
output rows into samples.

- Demands t1..t5 in percent, -100..100; a frame with any demand outside is rejected whole
  (``thrust_out_of_range``) and not published: half a command is not a command.
- flags bit0 enabled, bit1 emergency stop: disabled or stopped gives zero force whatever
  t1..t5 say (the demands are still reported as sent). Other flag bits are counted.
- Sample time is the receive time (the motion controller's command time; no latency is
  configured for it). seq gaps are counted (``thrust_gaps``), wrap included.
"""
from __future__ import annotations

import numpy as np

from drivers import can_kernel as k
from gateway.contract import icd
from gateway.contract.config import Config
from gateway.contract.schema import ThrustSample


def kernel_params(cfg: Config, params: np.ndarray, params_i: np.ndarray) -> None:
    # The static model of gateway.contract.icd.thrust_from_demand: F = F_fwd c|c| (c >= 0), F_rev c|c|.
    params[k.PARAM_F_FWD] = cfg.thrusters.forward_thrust_n
    params[k.PARAM_F_REV] = cfg.thrusters.reverse_thrust_n
    params_i[k.IPARAM_T_MIN], params_i[k.IPARAM_T_MAX] = icd.THRUST_PCT_MIN, icd.THRUST_PCT_MAX
    params_i[k.IPARAM_FL_ENABLED], params_i[k.IPARAM_FL_ESTOP] = icd.FLAG_ENABLED, icd.FLAG_ESTOP


def sample(o: list, f: list) -> ThrustSample:
    """One kernel output row (as lists) -> sample."""
    return ThrustSample(f[0], o[k.O_SEQ], o[k.O_T_DEMAND:k.O_T_DEMAND + 5], f[1:6], o[k.O_T_ENABLED] != 0,
                        o[k.O_T_ESTOP] != 0)


def samples(O: np.ndarray, OF: np.ndarray) -> list[ThrustSample]:
    """Many thrust output rows -> samples, a column at a time."""
    d = k.O_T_DEMAND
    return list(map(ThrustSample, OF[:, 0].tolist(), O[:, k.O_SEQ].tolist(), O[:, d:d + 5].tolist(),
                    OF[:, 1:6].tolist(), (O[:, k.O_T_ENABLED] != 0).tolist(), (O[:, k.O_T_ESTOP] != 0).tolist()))
