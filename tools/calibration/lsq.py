"""Bias and sensitivity by least squares over a dynamic run (paper 5.3, eq. 5.3).

The paper's form regresses the arm-derived value A on the sensor reading M, per axis:

    A = [1 M] [b' ; S']                      (N equations, 2 unknowns per axis)

and the full form puts all three readings on the right (A_i = b'_i + S'_i . m: the 3x3
matrix, whose off-diagonal terms are the axis misalignment). Extensions used here, all
still linear in the unknowns:

- temperature: A_i = b'_i + S'_i . m + k'_i T, when the run spans enough temperature;
- lever arm r (accelerometer only): the arm-derived specific force is f0 + K r
  (kinematics.py), so f0_i = b'_i + S'_i . m + k'_i T - K_i . r, one joint system over the
  three axes.

This "correction" form (true = S' m + k' T + b') is what a driver applies. The report and
the configuration use the sensor-model convention of docs/models.md section 3,
reading = S true + k T + b, so S = S'^-1, k = -S'^-1 k', b = -S'^-1 b' (b is the bias at
0 C when k is fitted). Standard errors go through the same map (delta method).

Standard errors: the samples of a low-passed signal are correlated, so the formal
covariance sigma^2 (X^T X)^-1 is inflated by N / N_eff with N_eff = 2 B T (B the filter
bandwidth, T the duration: the number of independent samples of a band-limited signal).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

FORMS = ("full", "per_axis")
AXES = "XYZ"


@dataclass
class TriadFit:
    kind: str                       # "accel" | "gyro"
    form: str                       # "full" | "per_axis"
    sensitivity: np.ndarray         # S (3x3), reading = S true + k T + b
    bias: np.ndarray                # b (3,), at 0 C when temp_coeff is fitted
    temp_coeff: np.ndarray          # k (3,), zeros unless fitted (or fixed from the config)
    temp_fitted: bool
    lever_arm_m: np.ndarray | None  # r (3,) when fitted
    se_sensitivity: np.ndarray
    se_bias: np.ndarray
    se_temp_coeff: np.ndarray | None
    se_lever_arm_m: np.ndarray | None
    residual_rms: np.ndarray        # per axis, truth units, at the fit's samples
    n_samples: int
    n_effective: float
    warnings: list[str] = field(default_factory=list)

    @property
    def residual_rms_total(self) -> float:
        return float(np.sqrt(np.sum(self.residual_rms ** 2)))

    def correct(self, readings: np.ndarray, temperature_c: np.ndarray | float = 0.0) -> np.ndarray:
        """true = S^-1 (reading - k T - b): what the drivers do with the configuration."""
        T = np.broadcast_to(np.asarray(temperature_c, dtype=float), (len(readings),))
        return (np.asarray(readings) - T[:, None] * self.temp_coeff - self.bias) @ np.linalg.inv(self.sensitivity).T


def _design(meas: np.ndarray, temp: np.ndarray | None, K: np.ndarray | None, form: str):
    """Stacked design matrix (3N x P) for the three axes, with its parameter layout."""
    N = len(meas)
    per = 1 + (3 if form == "full" else 1) + (1 if temp is not None else 0)
    P = 3 * per + (3 if K is not None else 0)
    X = np.zeros((3 * N, P))
    for i in range(3):
        rows = slice(i * N, (i + 1) * N)
        c = i * per
        X[rows, c] = 1.0
        if form == "full":
            X[rows, c + 1:c + 4] = meas
        else:
            X[rows, c + 1] = meas[:, i]
        if temp is not None:
            X[rows, c + per - 1] = temp
        if K is not None:
            X[rows, 3 * per:] = -K[:, i, :]
    return X, per


def _unpack(theta: np.ndarray, per: int, form: str, has_temp: bool, has_lever: bool):
    Sp, bp, kp = np.zeros((3, 3)), np.zeros(3), np.zeros(3)
    for i in range(3):
        c = i * per
        bp[i] = theta[c]
        if form == "full":
            Sp[i] = theta[c + 1:c + 4]
        else:
            Sp[i, i] = theta[c + 1]
        if has_temp:
            kp[i] = theta[c + per - 1]
    r = theta[3 * per:3 * per + 3] if has_lever else None
    return Sp, bp, kp, r


def _to_model(Sp: np.ndarray, bp: np.ndarray, kp: np.ndarray) -> np.ndarray:
    """Correction form (S', b', k') -> sensor-model form, flattened [S (9), b (3), k (3)]."""
    S = np.linalg.inv(Sp)
    return np.concatenate([S.ravel(), -S @ bp, -S @ kp])


def fit_triad(kind: str, truth: np.ndarray, readings: np.ndarray, *, form: str = "full",
              temperature_c: np.ndarray | None = None, fit_temperature: bool = False,
              fixed_temp_coeff: np.ndarray | None = None, lever_matrix: np.ndarray | None = None,
              n_effective: float | None = None, min_excitation: float = 0.0,
              max_se_sensitivity: float = 0.01, max_se_lever_arm_m: float = 0.01) -> TriadFit:
    """Fit reading = S true + k T + b (paper eq. 5.3 and its 3-axis form).

    truth: N x 3 arm-derived values (for the accelerometer with a fitted lever arm, the
    specific force at the plate origin f0; ``lever_matrix`` K then adds K r). readings:
    N x 3 nominal-transfer sensor readings at the same times, through the same filter.
    ``fixed_temp_coeff``: a known k (used when the run cannot fit one) taken off first.
    """
    if form not in FORMS:
        raise ValueError(f"least-squares form {form!r}: expected one of {', '.join(FORMS)}")
    truth = np.asarray(truth, dtype=float)
    meas = np.asarray(readings, dtype=float)
    N = len(truth)
    if truth.shape != (N, 3) or meas.shape != (N, 3):
        raise ValueError(f"truth and readings must both be N x 3, got {truth.shape} and {meas.shape}")
    if N < 20:
        raise ValueError(f"{N} samples are too few for the least squares")
    T = None if temperature_c is None else np.asarray(temperature_c, dtype=float)
    k_fixed = np.zeros(3) if fixed_temp_coeff is None else np.asarray(fixed_temp_coeff, float)
    if not fit_temperature and T is not None and np.any(k_fixed):
        meas = meas - T[:, None] * k_fixed  # known k off the readings first
    T_fit = T if fit_temperature else None
    X, per = _design(meas, T_fit, lever_matrix, form)
    y = truth.T.ravel()

    # Two steps: ordinary least squares, then each axis weighted by its residual spread.
    theta, *_ = np.linalg.lstsq(X, y, rcond=None)
    res = (y - X @ theta).reshape(3, N)
    sigma = np.maximum(np.sqrt(np.mean(res ** 2, axis=1)), 1e-12)
    w = np.repeat(1.0 / sigma, N)
    Xw = X * w[:, None]
    theta, *_ = np.linalg.lstsq(Xw, y * w, rcond=None)
    res = (y - X @ theta).reshape(3, N)
    dof = max(3 * N - X.shape[1], 1)
    s2 = float(np.sum((res * (1.0 / sigma)[:, None]) ** 2) / dof)
    n_eff = float(N if n_effective is None else min(max(n_effective, X.shape[1] / 3.0 + 1.0), N))
    cov = np.linalg.pinv(Xw.T @ Xw) * s2 * (N / n_eff)

    Sp, bp, kp, r = _unpack(theta, per, form, T_fit is not None, lever_matrix is not None)
    warnings: list[str] = []
    if abs(np.linalg.det(Sp)) < 1e-6:
        raise ValueError(f"{kind}: the fitted sensitivity is singular: the run does not excite the sensor")
    model = _to_model(Sp, bp, kp)
    # Delta method: numerical Jacobian of the map to the model form.
    J = np.zeros((len(model), len(theta)))
    for j in range(len(theta)):
        h = 1e-7 * max(1.0, abs(theta[j]))
        t2 = theta.copy()
        t2[j] += h
        J[:, j] = (_to_model(*_unpack(t2, per, form, T_fit is not None, lever_matrix is not None)[:3]) - model) / h
    se_model = np.sqrt(np.maximum(np.diag(J @ cov @ J.T), 0.0))
    S, b, k = model[:9].reshape(3, 3), model[9:12], model[12:15]
    se_S, se_b, se_k = se_model[:9].reshape(3, 3), se_model[9:12], se_model[12:15]
    if form == "per_axis":
        se_S = np.diag(np.diag(se_S))
    se_r = None
    if r is not None:
        se_r = np.sqrt(np.maximum(np.diag(cov)[3 * per:3 * per + 3], 0.0))

    # Excitation: the motion must swing each axis enough to separate scale from bias.
    spread = np.std(truth if lever_matrix is None else truth + lever_matrix @ r, axis=0)
    for i in range(3):
        if spread[i] < min_excitation or se_S[i, i] > max_se_sensitivity:
            warnings.append(f"{kind} axis {AXES[i]} is not excited enough to determine its sensitivity: "
                            f"true value spread {spread[i]:.4g}, sensitivity standard error {se_S[i, i]:.3g} "
                            f"(limit {max_se_sensitivity})")
    if se_r is not None and np.any(se_r > max_se_lever_arm_m):
        warnings.append(f"{kind}: the lever arm is poorly determined (standard errors "
                        f"{np.round(se_r, 4).tolist()} m, limit {max_se_lever_arm_m} m): rotate faster, "
                        "or give --lever-arm")
    if not fit_temperature:
        k = k_fixed.copy()
        se_k = None
    return TriadFit(kind=kind, form=form, sensitivity=S, bias=b, temp_coeff=k, temp_fitted=fit_temperature,
                    lever_arm_m=None if r is None else r.copy(), se_sensitivity=se_S, se_bias=se_b,
                    se_temp_coeff=se_k if fit_temperature else None, se_lever_arm_m=se_r,
                    residual_rms=np.sqrt(np.mean(res ** 2, axis=1)), n_samples=N, n_effective=n_eff,
                    warnings=warnings)
