"""Zenoh kinds published by the services (registered with gateway.contract.schema).

The MAVLink bridge's:

- ``<prefix>/params`` :class:`ParamChange`: a parameter set over MAVLink (or restored from the
  overlay file at start-up) that the owner of the setting should apply live. ``key`` is the
  dotted configuration key (``estimator.gate_probability``), ``value`` is in the
  configuration's units (``site.declination_deg`` in degrees even though COMPASS_DEC is
  radians on MAVLink). Apply it with :func:`gateway.services.mavlink.params.apply_change`.
- ``<prefix>/mavlink/links`` :class:`GcsLink`: a ground station connected or lost.

The supervisor's (gateway/services/supervisor.py):

- ``<prefix>/service/event`` :class:`ServiceEvent`: a component started, exited or hung.
- ``<prefix>/service/health`` :class:`ServiceHealth`: every component's state.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from gateway.contract.schema import Message, register


@register
@dataclass
class ParamChange(Message):
    KIND: ClassVar[str] = "param_change"
    KEY: ClassVar[str] = "params"
    t_s: float              # wall-clock time of the change
    name: str               # MAVLink parameter id (COMPASS_DEC, KMB_EST_GATE_P, ...)
    key: str                # dotted configuration key
    value: float            # new value, configuration units
    previous: float
    source: str             # "mavlink 255/190 udpin:0.0.0.0:14550" or "overlay <path>"
    persisted: bool         # written to the overlay file


@register
@dataclass
class GcsLink(Message):
    KIND: ClassVar[str] = "mavlink_link"
    KEY: ClassVar[str] = "mavlink/links"
    t_s: float              # wall-clock time of the event
    endpoint: str           # bridge endpoint (udpin:0.0.0.0:14550, ...)
    peer: str               # remote address, or the endpoint for point-to-point links
    system_id: int          # the GCS's MAVLink system and component
    component_id: int
    connected: bool
    event: str              # "connected" | "lost"
    gcs_connected: int      # ground stations connected after this event


@register
@dataclass
class ServiceEvent(Message):
    """Something an operator should see (a STATUSTEXT): component start, exit, restart."""
    KIND: ClassVar[str] = "service_event"
    KEY: ClassVar[str] = "service/event"
    t_s: float                  # wall-clock time
    severity: int               # MAV_SEVERITY: 3 error (crash), 4 warning, 6 info
    component: str
    event: str                  # started | exited | stopped | killed | hung
    text: str                   # <= 50 characters: fits one STATUSTEXT
    exit_code: int | None = None
    restarts: int = 0


@register
@dataclass
class ServiceHealth(Message):
    """The supervisor's view of every component, at service.health_rate_hz."""
    KIND: ClassVar[str] = "service_health"
    KEY: ClassVar[str] = "service/health"
    t_s: float
    uptime_s: float
    sim: bool
    components: dict[str, dict[str, Any]]  # name -> state, pid, restarts, up_s, last_exit
