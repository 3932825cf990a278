"""The MAVLink bridge: the Kambara gateway as a submarine for QGroundControl, MAVProxy, MAVSDK.

MAVLink 2 only. ``MAVLINK20`` must be set before pymavlink's ``mavutil`` is imported anywhere
in the process (it picks the protocol version at import), so this package sets it first and
every module of the bridge takes the dialect from here.

Dialect: ``ardupilotmega`` (a superset of ``common``), because the bridge presents itself as an
ArduSub-like autopilot (see docs/mavlink.md, "HEARTBEAT") and a GCS talking to ArduPilot uses
ArduPilot messages (AUTOPILOT_VERSION_REQUEST, EKF_STATUS_REPORT).
"""
from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

__all__ = ["mavlink"]
