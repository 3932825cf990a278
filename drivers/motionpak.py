"""MotionPak over ADC1: the three frames of a conversion (MP_GYRO, MP_ACCEL, MP_AUX) grouped by
``seq`` into one calibrated :class:`MotionPakSample` in {B}. Pure: frames in, samples out.

The grouping runs compiled, in drivers/can_kernel.py (the MotionPak section), for the live
driver and the replay alike; this module sets its parameters from the configuration
(:func:`kernel_params`) and turns its output rows into samples (:func:`samples`).

What the ICD leaves to the driver, decided here:

- Grouping. Frames of one conversion share ``seq``; the bus may reorder or drop them. A
  conversion is published as soon as its three frames are in. One still missing a frame
  ``group_timeout_s`` after its first frame arrived (timed on the frames' own receive
  timestamps, so replay behaves as live) is published with ``partial=True`` and ``None`` for
  the lost frame's quantities. Samples leave strictly in conversion order: a complete
  conversion waits behind an older unresolved one (at most ``group_timeout_s``), so sensor
  times are monotonic downstream.
- Gaps. A conversion none of whose frames ever came is one gap, counted exactly, including
  across the 255 -> 0 wrap. Beyond one wrap (an outage of more than 2.56 s) the number of
  wraps is taken from the elapsed receive time. A conversion whose frames come after a later
  conversion's (reordering) is not a gap if it comes within ``group_timeout_s``.
- Late and duplicate frames (after their conversion was published, or twice) are rejected
  and counted, never merged into a later conversion.
- Restart (status bit2, or the heartbeat's boot-up, see :mod:`drivers.can_decoder`): what
  is pending is published, missing conversions are counted as gaps, and seq tracking starts
  again from the next frame without counting a gap; the first conversion carries
  ``restart=True``. A restart without either sign looks like lost data and is counted so.
- Validity: status bit1 in any frame, or the reference monitor outside 2.45-2.55 V, makes
  the conversion invalid (``valid=False``, values still shown). So does a temperature channel
  at full scale, or an unknown temperature when the calibration needs one.
- Clipping: an axis is clipped when its channel is at full scale (+/-32767, -32768); status
  bit0 without such a channel marks the whole frame clipped (counted as inconsistent). After
  calibration an output axis is clipped when it depends (through S^-1) on a clipped channel.
- Calibration (docs/models.md section 3, reading = S true + k T + b): true = S^-1 (reading - k T - b),
  T the MotionPak temperature of the same conversion (else the last one seen).
- Sample time = earliest receive timestamp of the conversion's frames - ``latency_s``
  (GYRO is sent first, at sample time + latency).
"""
from __future__ import annotations

import math

import numpy as np

from drivers import can_kernel as k
from gateway.contract import icd
from gateway.contract.config import Config
from gateway.contract.schema import MotionPakSample

GYRO, ACCEL, AUX = 0, 1, 2
FRAME_KIND = {icd.MP_GYRO: GYRO, icd.MP_ACCEL: ACCEL, icd.MP_AUX: AUX}
_CLIP_AXES = tuple(tuple(bool(bits >> i & 1) for i in range(3)) for bits in range(8))


class ImuCalibration:
    """true = S^-1 (reading - k T - b) per instrument (docs/models.md section 3), as the kernel's
    parameters (drivers/can_kernel.py applies it)."""

    def __init__(self, cfg: Config, apply: bool = True):
        cal = cfg.calibration
        eye, zero = np.eye(3), np.zeros(3)
        self.gyro_Sinv = np.linalg.inv(cal.gyro_sensitivity) if apply else eye
        self.gyro_k = np.array(cal.gyro_temp_coeff_rad_s_per_c, dtype=float) if apply else zero
        self.gyro_b = np.array(cal.gyro_bias_rad_s, dtype=float) if apply else zero
        self.accel_Sinv = np.linalg.inv(cal.accel_sensitivity) if apply else eye
        self.accel_k = np.array(cal.accel_temp_coeff_m_s2_per_c, dtype=float) if apply else zero
        self.accel_b = np.array(cal.accel_bias_m_s2, dtype=float) if apply else zero
        # Which readings each output axis depends on (for clipping after the inversion).
        self.gyro_dep = np.abs(self.gyro_Sinv) > 1e-12
        self.accel_dep = np.abs(self.accel_Sinv) > 1e-12
        # The nominal unit (identity, zeros) passes the readings through untouched.
        self.gyro_identity = bool(np.array_equal(self.gyro_Sinv, eye) and not self.gyro_k.any()
                                  and not self.gyro_b.any())
        self.accel_identity = bool(np.array_equal(self.accel_Sinv, eye) and not self.accel_k.any()
                                   and not self.accel_b.any())

    def needs_temperature(self, which: str) -> bool:
        return bool((self.gyro_k if which == "gyro" else self.accel_k).any())


def kernel_params(cfg: Config, params: np.ndarray, params_i: np.ndarray,
                  apply_calibration: bool = True) -> ImuCalibration:
    """Fill the MotionPak part of the kernel's parameters; returns the calibration."""
    mp = cfg.sensors.motionpak
    period_s = 1.0 / mp.rate_hz
    params[k.PARAM_PERIOD] = period_s
    params[k.PARAM_TIMEOUT] = mp.group_timeout_s
    params[k.PARAM_LATENCY] = mp.latency_s
    params[k.PARAM_SAME_CONV_S] = 0.5 * icd.SEQ_MODULO * period_s   # the same seq a wrap later is another conversion
    # The nominal transfers of gateway.contract.icd are linear (affine for temperature): their slopes
    # once here, so a conversion costs a few multiplications.
    params[k.PARAM_K_GYRO] = float(icd.gyro_counts_to_rad_s(1, cfg.icd))
    params[k.PARAM_K_ACCEL] = float(icd.accel_counts_to_m_s2(1, cfg.icd))
    params[k.PARAM_K_VOLT] = float(icd.counts_to_volts(1, cfg.icd))
    t0_c = icd.temperature_counts_to_c(0, cfg.icd)
    params[k.PARAM_T0_C] = t0_c
    params[k.PARAM_K_TEMP] = icd.temperature_counts_to_c(1, cfg.icd) - t0_c
    params[k.PARAM_VREF_MIN] = cfg.icd.vref_min_v
    params[k.PARAM_VREF_MAX] = cfg.icd.vref_max_v
    # How many conversions back a frame may still belong to (reordering within the timeout).
    params_i[k.IPARAM_WINDOW] = max(2, math.ceil(mp.group_timeout_s / period_s) + 1)
    cal = ImuCalibration(cfg, apply_calibration)
    params[k.PARAM_GK:k.PARAM_GK + 3], params[k.PARAM_GB:k.PARAM_GB + 3] = cal.gyro_k, cal.gyro_b
    params[k.PARAM_AK:k.PARAM_AK + 3], params[k.PARAM_AB:k.PARAM_AB + 3] = cal.accel_k, cal.accel_b
    params_i[k.IPARAM_G_IDENT], params_i[k.IPARAM_A_IDENT] = cal.gyro_identity, cal.accel_identity
    params_i[k.IPARAM_G_NEEDS_T] = cal.needs_temperature("gyro")
    params_i[k.IPARAM_A_NEEDS_T] = cal.needs_temperature("accel")
    params[k.PARAM_GSINV:k.PARAM_GSINV + 9] = cal.gyro_Sinv.ravel()
    params[k.PARAM_ASINV:k.PARAM_ASINV + 9] = cal.accel_Sinv.ravel()
    params_i[k.IPARAM_GDEP:k.IPARAM_GDEP + 9] = cal.gyro_dep.ravel()
    params_i[k.IPARAM_ADEP:k.IPARAM_ADEP + 9] = cal.accel_dep.ravel()
    return cal


def sample(o: list, f: list) -> MotionPakSample:
    """One output row (as lists) -> sample, None for a lost frame's quantities."""
    m = o[k.O_MP_MASK]
    return MotionPakSample(f[0], o[k.O_SEQ], f[1:4] if m & 1 else None, f[4:7] if m & 2 else None,
                           f[7] if m & 4 else None, f[8] if m & 4 else None, list(_CLIP_AXES[o[k.O_MP_GCLIP]]),
                           list(_CLIP_AXES[o[k.O_MP_ACLIP]]), o[k.O_MP_VALID] != 0, o[k.O_MP_PARTIAL] != 0,
                           o[k.O_MP_RESTART] != 0)


def samples(O: np.ndarray, OF: np.ndarray) -> list[MotionPakSample]:
    """Many MotionPak output rows (calibrated) -> samples, a column at a time."""
    if len(O) == 0:
        return []
    mask, gclip, aclip = O[:, k.O_MP_MASK], O[:, k.O_MP_GCLIP], O[:, k.O_MP_ACLIP]
    t, rate, force = OF[:, 0].tolist(), OF[:, 1:4].tolist(), OF[:, 4:7].tolist()
    temp, vref = OF[:, 7].tolist(), OF[:, 8].tolist()
    seq = O[:, k.O_SEQ].tolist()
    valid = (O[:, k.O_MP_VALID] != 0).tolist()
    partial = (O[:, k.O_MP_PARTIAL] != 0).tolist()
    restart = (O[:, k.O_MP_RESTART] != 0).tolist()
    state = MotionPakSample
    if (mask == 7).all() and not gclip.any() and not aclip.any():  # the common case
        return [state(a, b, c, d, e, g, [False, False, False], [False, False, False], h, p, r)
                for a, b, c, d, e, g, h, p, r in zip(t, seq, rate, force, temp, vref, valid, partial, restart)]
    ax = _CLIP_AXES
    return [state(t[j], seq[j], rate[j] if m & 1 else None, force[j] if m & 2 else None, temp[j] if m & 4 else None,
              vref[j] if m & 4 else None, list(ax[gc]), list(ax[ac]), valid[j], partial[j], restart[j])
            for j, (m, gc, ac) in enumerate(zip(mask.tolist(), gclip.tolist(), aclip.tolist()))]
