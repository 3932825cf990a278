"""One MAVLink parameter: its name, where its value lives, its type (for params.py, ardusub.py)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from gateway.contract.config import Config

from . import mavlink as mav

REAL32, INT16, INT32 = mav.MAV_PARAM_TYPE_REAL32, mav.MAV_PARAM_TYPE_INT16, mav.MAV_PARAM_TYPE_INT32
INT_LIMITS = {
    mav.MAV_PARAM_TYPE_UINT8: (0, 255), mav.MAV_PARAM_TYPE_INT8: (-128, 127),
    mav.MAV_PARAM_TYPE_UINT16: (0, 65535), mav.MAV_PARAM_TYPE_INT16: (-32768, 32767),
    mav.MAV_PARAM_TYPE_UINT32: (0, 2**32 - 1), mav.MAV_PARAM_TYPE_INT32: (-2**31, 2**31 - 1),
}


@dataclass(frozen=True)
class ParamDef:
    name: str               # MAVLink param_id, at most 16 characters
    key: str                # dotted configuration key ("[0]" indexes a list); "" with fn
    ptype: int = REAL32
    scale: float = 1.0      # MAVLink value = configuration value * scale
    readonly: bool = False
    doc: str = ""
    fn: Callable[[Config], float] | None = None   # a read-only value derived from the configuration
