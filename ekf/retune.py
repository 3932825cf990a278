"""Live retuning: a running filter takes a new configuration without losing its state.

A parameter set over MAVLink (gateway/services/mavlink/params.py, published as ParamChange on
``<prefix>/params``) must apply live. Rather than keeping a hand-written list of which
attributes come from which keys (a list that would rot as the filter grows), the values
derived from the configuration are found by construction: build the object fresh from the
old and from the new configuration, and copy into the live object every attribute whose
fresh value differs. Attributes equal in both fresh objects are state (estimates,
covariance, counters, clocks) or unaffected by the change, and are kept.
"""
from __future__ import annotations

import numpy as np


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.shape == b.shape \
            and bool(np.array_equal(a, b))
    if isinstance(a, (int, float, str, bool, type(None), tuple)):
        return type(a) is type(b) and a == b
    if isinstance(a, (dict, list)):
        return type(a) is type(b) and len(a) == 0 and len(b) == 0
    return False  # other objects (models, configs) come from the configuration: replace them


def transfer_derived(live, fresh_old, fresh_new, keep: tuple[str, ...] = ()) -> list[str]:
    """Copy into ``live`` the attributes of ``fresh_new`` that differ from ``fresh_old``.

    Returns the names copied. ``keep``: attributes never copied (live objects holding state).
    """
    changed = []
    old = vars(fresh_old)
    for name, value in vars(fresh_new).items():
        if name in keep or _same(old.get(name), value):
            continue
        setattr(live, name, value)
        changed.append(name)
    return changed
