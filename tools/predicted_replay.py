"""``kambara replay --predicted-out FILE``: the state the live service publishes on
``<prefix>/state``, the fused state carried forward to every conversion's time by the output
predictor (ekf/output_predictor.py), as a CSV with the state CSV's columns.

The replay's own ``--out`` is the fused state (on the reorder window's horizon) and stays
what it was. The predicted state needs the samples one at a time in arrival order, as the
service gets them (each conversion is predicted to before it is pushed into the reorder
window), so this is a second pass over the captures through the decoders' per-frame path:
slower than the compiled chunked replay, and only run when asked for.
"""
from __future__ import annotations

from typing import Iterable

from ekf.estimator import Estimator
from ekf.output_predictor import PredictedStates
from gateway.contract.config import Config
from gateway.contract.schema import MotionPakSample
from gateway.services.validation import Limits, implausible


def predicted_rows(cfg: Config, samples: Iterable) -> tuple[list[tuple], list[tuple]]:
    """(predicted rows, fused rows) of driver samples in arrival order, as the service makes them."""
    fused: list[tuple] = []
    est = Estimator(cfg, on_state=lambda row: (fused.append(row), pred.fused()))
    pred = PredictedStates(est)
    limits = Limits.from_config(cfg)
    out: list[tuple] = []
    for s in samples:
        if implausible(s, limits) is not None:
            continue
        if type(s) is MotionPakSample and pred.imu(s) and est.initialised:
            out.append(pred.row())
        est.push(s)
    est.flush()
    return out, fused


def capture_samples(cfg: Config, can_path, tcm2_path):
    """The decoders' samples of two captures, in the order the drivers would publish them."""
    from tools.replay import decode_events, merged_captures
    return decode_events(cfg, merged_captures(can_path, tcm2_path))


def mcap_samples(mcap_path):
    from gateway.services.recorder import read_mcap
    from gateway.contract.schema import DepthSample, Tcm2Sample, ThrustSample
    for r in read_mcap(mcap_path, kinds=(MotionPakSample, DepthSample, Tcm2Sample, ThrustSample)):
        if r.msg is not None:
            yield r.msg


def write_predicted(cfg: Config, out_path, *, can_path=None, tcm2_path=None, mcap_path=None) -> int:
    """The predicted state CSV of captures (or a recording); returns the rows written."""
    from tools.replay import write_state_csv
    samples = mcap_samples(mcap_path) if mcap_path is not None else capture_samples(cfg, can_path, tcm2_path)
    rows, _ = predicted_rows(cfg, samples)
    write_state_csv(rows, out_path)
    return len(rows)
