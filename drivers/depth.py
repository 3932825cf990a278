"""Depth transducer (DEPTH frame, ADC1 ch8 pressure, ch9 excitation): ratiometric gauge
pressure -> depth of the transducer below the surface zero. Pure: frames in, samples out.
Runs compiled in drivers/can_kernel.py (the depth section); this module sets its parameters
(:func:`kernel_params`) and turns its output rows into samples (:func:`samples`).

    p = 5 bar * (V_p * 5.0 / (2 * V_exc) - 0.5) / 4.0        (ICD section 1, gateway.contract.icd)
    depth_m = p / (rho g) - zero - b_d                      (docs/models.md section 3: depth after the surface zero)

Decided here (the ICD says only "the surface reading captured at start"):
- The surface zero is the mean of the first ``sensors.depth.surface_zero_samples`` usable
  readings (1 s at 20 Hz nominal), and again after :meth:`DepthDecoder.zero` (a command).
  Samples published while it is being taken carry ``valid=False`` (depth relative to the
  running mean). A mean deeper than ``surface_zero_max_m`` is refused (the gateway was
  started, or the command given, under water): the previous zero stays (0 at start), the
  refusal is counted and logged.
- Invalid (published, ``valid=False``): status bit1; the same conversion's MotionPak frames
  said reference fault; pressure or excitation at full scale or status bit0 (``clipped``);
  output beyond the transducer's 0.5-4.5 V span (+/- margin). Rejected (not published): an
  excitation at or below 0 V, where the formula has no value.
- Sample time: the conversion's (the MotionPak frames of the same seq, see drivers.motionpak)
  when they were seen, else the DEPTH frame's receive time - ``sensors.depth.latency_s``
  (DEPTH is the fourth frame of its conversion on the bus, ~0.75 ms after GYRO).
- A lost DEPTH frame (a seq % 5 == 0 conversion without one) is counted in ``depth_gaps``;
  the 255 -> 0 step is one conversion, as the ICD warns.
"""
from __future__ import annotations

import numpy as np

from drivers import can_kernel as k
from gateway.contract import icd
from gateway.contract.config import Config
from gateway.contract.schema import DepthSample


def kernel_params(cfg: Config, params: np.ndarray, params_i: np.ndarray, apply_calibration: bool = True) -> None:
    d = cfg.sensors.depth
    period_s = 1.0 / cfg.sensors.motionpak.rate_hz  # seq counts conversions
    params[k.PARAM_D_LATENCY] = d.latency_s
    params[k.PARAM_ADC_FS_V] = cfg.icd.adc_full_scale_v        # V = counts * 5.0 / 32768
    params[k.PARAM_D_NOMINAL_EXC] = 2.0 * cfg.icd.vref_nominal_v  # the ICD's 5.0 V
    params[k.PARAM_D_DIVIDER] = cfg.icd.depth_excitation_divider
    params[k.PARAM_D_FS_PA] = cfg.icd.depth_full_scale_pa
    # The output as a nominal 5 V excitation would give it must lie on the transducer's span.
    params[k.PARAM_D_MIN_V] = icd.DEPTH_OUTPUT_MIN_V
    params[k.PARAM_D_OUT_LO] = icd.DEPTH_OUTPUT_MIN_V - icd.DEPTH_OUTPUT_MARGIN_V
    params[k.PARAM_D_OUT_HI] = icd.DEPTH_OUTPUT_MAX_V + icd.DEPTH_OUTPUT_MARGIN_V
    params[k.PARAM_D_RHO_G] = cfg.vehicle.water_density_kg_m3 * icd.G   # depth = p / (rho g)
    params[k.PARAM_D_BIAS] = cfg.calibration.depth_bias_m if apply_calibration else 0.0
    params[k.PARAM_D_ZERO_MAX] = d.surface_zero_max_m
    params[k.PARAM_D_PERIOD] = period_s
    params[k.PARAM_D_DUP_S] = 0.5 * icd.SEQ_MODULO * period_s     # the same seq within half a wrap: a duplicate
    params[k.PARAM_D_LATE_S] = icd.SEQ_MODULO * period_s / 2      # a step back of <= 5 within it: late
    params_i[k.IPARAM_N_ZERO] = d.surface_zero_samples
    params_i[k.IPARAM_DEPTH_EVERY] = icd.DEPTH_EVERY_SEQ
    params_i[k.IPARAM_DEPTH_SLOTS] = icd.DEPTH_SLOTS_PER_WRAP


def sample(o: list, f: list) -> DepthSample:
    """One kernel output row (as lists) -> sample."""
    return DepthSample(f[0], o[k.O_SEQ], f[1], f[2], f[3], o[k.O_D_VALID] != 0, o[k.O_D_CLIPPED] != 0)


def samples(O: np.ndarray, OF: np.ndarray) -> list[DepthSample]:
    """Many depth output rows -> samples, a column at a time."""
    return list(map(DepthSample, OF[:, 0].tolist(), O[:, k.O_SEQ].tolist(), OF[:, 1].tolist(), OF[:, 2].tolist(),
                    OF[:, 3].tolist(), (O[:, k.O_D_VALID] != 0).tolist(), (O[:, k.O_D_CLIPPED] != 0).tolist()))
