"""Smoothing differentiators for uniformly sampled arm data (paper 5.2).

The paper turned arm positions and angles into rates and accelerations with a 4th-order
Butterworth differentiator and named its noise the weak point; it proposed an acausal
(zero-phase) filter and a linear-phase filter as improvements. All three are here:

- ``causal``: 4th-order Butterworth low-pass run forward (``sosfilt``), then backward
  differences. This is the paper's filter: it lags the signal by its group delay.
- ``zero_phase``: the same low-pass run forward and backward (``sosfiltfilt``, so the
  magnitude response is squared: the -3 dB point moves down to about 0.8 fc), then central
  differences. No lag.
- ``savgol``: Savitzky-Golay smoothing (local polynomial, linear phase, centred: no lag),
  the window chosen so that its -3 dB frequency is about ``cutoff_hz``, then central
  differences. (The filter's own derivative outputs are not used: the deriv=2 response
  is not the deriv=0 response times (jw)^2 — at 1 Hz with a 3 Hz cubic window they differ
  by 12 % — so the truth would no longer see the filter the sensor stream sees.)

All three are "low-pass, then differences", and differences commute with the low-pass, so
d/dt of the smoothed poses is the smoothed d/dt of the poses: the same filter on both sides.

The comparison rule of the calibration: whatever smoothing the truth went through, the
sensor stream it is compared with goes through the same (:meth:`Differentiator.smooth`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import signal

METHODS = ("zero_phase", "causal", "savgol")


@dataclass(frozen=True)
class Differentiator:
    method: str = "zero_phase"
    cutoff_hz: float = 2.0
    order: int = 4           # Butterworth order (the paper: 4)
    polyorder: int = 3       # Savitzky-Golay polynomial order

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"differentiator method {self.method!r}: expected one of {', '.join(METHODS)}")
        if not self.cutoff_hz > 0:
            raise ValueError(f"differentiator cutoff {self.cutoff_hz!r} Hz: must be positive")

    # ------------------------------------------------------------------ helpers
    def _check_rate(self, fs_hz: float) -> None:
        if self.cutoff_hz >= 0.5 * fs_hz:
            raise ValueError(f"cutoff {self.cutoff_hz} Hz is not below the Nyquist frequency of {fs_hz} Hz sampling")

    def sos(self, fs_hz: float) -> np.ndarray:
        self._check_rate(fs_hz)
        return signal.butter(self.order, self.cutoff_hz, btype="low", fs=fs_hz, output="sos")

    def savgol_window(self, fs_hz: float) -> int:
        """Odd window length whose -3 dB frequency is about the cutoff.

        Schafer (2011), "What is a Savitzky-Golay filter?": f_3dB ~ (N + 1) / (3.2 M - 4.6)
        in units of the Nyquist frequency, for polynomial order N and half-width M.
        """
        self._check_rate(fs_hz)
        fc_nyq = self.cutoff_hz / (0.5 * fs_hz)
        half = int(np.ceil(((self.polyorder + 1) / fc_nyq + 4.6) / 3.2))
        return max(2 * half + 1, self.polyorder + 2 + (self.polyorder + 1) % 2)

    def settle_s(self) -> float:
        """Time the filter needs to forget an edge (start, end, gap): samples closer are dropped."""
        return 2.0 / self.cutoff_hz

    # ------------------------------------------------------------------ the filters
    def smooth(self, x: np.ndarray, fs_hz: float) -> np.ndarray:
        """The low-pass part alone, along axis 0 (what the compared sensor stream goes through)."""
        x = np.asarray(x, dtype=float)
        if self.method == "savgol":
            w = self.savgol_window(fs_hz)
            _check_length(x, w)
            # Twice: one pass has sidelobes that let doubly differentiated quantisation noise
            # through (the position ticks); two passes square them, as filtfilt does for the
            # Butterworth.
            y = signal.savgol_filter(x, w, self.polyorder, axis=0, mode="interp")
            return signal.savgol_filter(y, w, self.polyorder, axis=0, mode="interp")
        sos = self.sos(fs_hz)
        if self.method == "causal":
            # Start in steady state at the first value: no step transient at t0.
            zi = signal.sosfilt_zi(sos).reshape(sos.shape[0], 2, *([1] * (x.ndim - 1))) * x[0]
            return signal.sosfilt(sos, x, axis=0, zi=zi)[0]
        _check_length(x, 3 * (2 * sos.shape[0] + 1))
        return signal.sosfiltfilt(sos, x, axis=0)

    def derivatives(self, x: np.ndarray, fs_hz: float, n: int = 2) -> list[np.ndarray]:
        """[smoothed x, dx/dt, ..., d^n x/dt^n] along axis 0, sampled at fs_hz."""
        x = np.asarray(x, dtype=float)
        dt = 1.0 / fs_hz
        out = [self.smooth(x, fs_hz)]
        for _ in range(n):
            y = out[-1]
            if self.method == "causal":
                # Backward difference: uses only the past (the first sample copies the second).
                d = np.empty_like(y)
                d[1:] = (y[1:] - y[:-1]) / dt
                d[0] = d[1] if len(y) > 1 else 0.0
            else:
                d = np.gradient(y, dt, axis=0)
            out.append(d)
        return out


def _check_length(x: np.ndarray, need: int) -> None:
    if len(x) <= need:
        raise ValueError(f"{len(x)} samples are too few for the differentiator (need more than {need})")
