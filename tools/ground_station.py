"""A pymavlink ground station and an in-process bridge, for tests, the bench and manual checks.

    with BridgeHarness(cfg, endpoints=["udpin:127.0.0.1:PORT"], workdir=tmp) as h:
        gcs = GroundStation("udpout:127.0.0.1:PORT")
        gcs.wait("HEARTBEAT")
        rates = gcs.rates(3.0)

The harness runs the bridge on its own Zenoh peer (listening on a loopback endpoint) and a
second peer for the "vehicle" side (state source, test subscriptions), like the real system.
"""
from __future__ import annotations

import collections
import dataclasses
import threading
import time
from pathlib import Path

from gateway.services.mavlink import mavlink as mav  # noqa: F401 - sets MAVLINK20 before mavutil is imported
from pymavlink import mavutil  # noqa: E402

from gateway.contract.config import Config  # noqa: E402


class GroundStation:
    """A minimal GCS over pymavlink's mavutil: heartbeats, waits, rates, params, commands."""

    def __init__(self, url: str, *, sysid: int = 255, compid: int = 190, key: bytes | None = None,
                 target_system: int = 1, target_component: int = 1, verify: bool = True):
        self.conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=compid,
                                               dialect="ardupilotmega", autoreconnect=True)
        self.target = (target_system, target_component)
        if key is not None:
            # verify=False: a GCS with the wrong key still decodes what it receives.
            self.conn.setup_signing(key, sign_outgoing=True,
                                    allow_unsigned_callback=None if verify else (lambda _m, _id: True))
        self._last_hb = 0.0

    @property
    def mav(self):
        return self.conn.mav

    def heartbeat(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_hb >= 0.5:
            self._last_hb = now
            self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def recv(self, timeout: float = 0.05):
        self.heartbeat()
        return self.conn.recv_match(blocking=True, timeout=timeout)

    def wait(self, mtype: str | tuple[str, ...], timeout: float = 5.0, cond=None):
        """The next message of a type (and matching cond), or None after timeout."""
        types = (mtype,) if isinstance(mtype, str) else mtype
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.recv(min(0.05, max(0.0, end - time.monotonic())))
            if m is not None and m.get_type() in types and (cond is None or cond(m)):
                return m
        return None

    def collect(self, seconds: float) -> dict[str, list[tuple[float, object]]]:
        out: dict[str, list] = collections.defaultdict(list)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = self.recv(0.02)
            if m is not None:
                out[m.get_type()].append((time.monotonic(), m))
        return out

    @staticmethod
    def rate(samples: list[tuple[float, object]]) -> float:
        if len(samples) < 2:
            return 0.0
        return (len(samples) - 1) / (samples[-1][0] - samples[0][0])

    def rates(self, seconds: float) -> dict[str, float]:
        return {k: self.rate(v) for k, v in self.collect(seconds).items()}

    # ------------------------------------------------------------------ protocols

    def params(self, timeout: float = 5.0) -> dict[str, tuple[float, int, int]]:
        """PARAM_REQUEST_LIST: {name: (value, type, index)} once param_count have arrived."""
        self.conn.mav.param_request_list_send(*self.target)
        got: dict[str, tuple[float, int, int]] = {}
        count = None
        end = time.monotonic() + timeout
        while time.monotonic() < end and (count is None or len(got) < count):
            m = self.recv(0.05)
            if m is not None and m.get_type() == "PARAM_VALUE":
                got[m.param_id] = (m.param_value, m.param_type, m.param_index)
                count = m.param_count
        return got

    def set_param(self, name: str, value: float, ptype: int, timeout: float = 2.0):
        self.conn.mav.param_set_send(*self.target, name.encode(), value, ptype)
        return self.wait("PARAM_VALUE", timeout, cond=lambda m: m.param_id == name)

    def read_param(self, name: str = "", index: int = -1, timeout: float = 2.0):
        self.conn.mav.param_request_read_send(*self.target, name.encode(), index)
        return self.wait("PARAM_VALUE", timeout, cond=lambda m: (m.param_id == name) if index < 0
                         else m.param_index == index)

    def command(self, command: int, *params: float, timeout: float = 2.0, use_int: bool = False):
        p = list(params) + [0.0] * (7 - len(params))
        if use_int:
            self.conn.mav.command_int_send(*self.target, 0, command, 0, 0, *p[:4], int(p[4]), int(p[5]), p[6])
        else:
            self.conn.mav.command_long_send(*self.target, command, 0, *p)
        return self.wait("COMMAND_ACK", timeout, cond=lambda m: m.command == command)

    def close(self) -> None:
        self.conn.close()


class BridgeHarness:
    """A bridge (own thread, own Zenoh peer) and a vehicle-side Zenoh peer with a state source."""

    def __init__(self, cfg: Config, *, endpoints: list[str], workdir: str | Path, zenoh_port: int,
                 state: bool = True, samples: bool = True, state_rate_hz: float = 100.0,
                 tlog: str | Path | None = None, source_mode: str = "peer", **mavlink):
        from gateway.contract.bus import Bus
        from tools.state_source import StateSource

        from gateway.services.mavlink.bridge import Bridge

        self.workdir = Path(workdir)
        mavlink.setdefault("params_file", str(self.workdir / "mavlink-params.toml"))
        self.cfg = cfg.replace(mavlink=dataclasses.replace(cfg.mavlink, endpoints=tuple(endpoints), **mavlink))
        endpoint = f"tcp/127.0.0.1:{zenoh_port}"
        self.bridge_bus = Bus.open(self.cfg.zenoh, listen=[endpoint])
        # "client": the state source is a client of the bridge's peer, as a vehicle's components
        # are of its hub, so that a router connected to that peer also gets the source's data.
        self.bus = Bus.open(self.cfg.zenoh, mode=source_mode, connect=[endpoint], listen=[])
        self.bridge = Bridge(self.cfg, self.bridge_bus, tlog=tlog).open()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.bridge.serve, args=(self.stop,), name="bridge", daemon=True)
        self.thread.start()
        self._wait_peers()
        self.source = StateSource(self.bridge.cfg, self.bus, rate_hz=state_rate_hz, samples=samples).start() \
            if state else None

    def _wait_peers(self, timeout: float = 3.0) -> None:
        """Until the two Zenoh peers see each other (a state published earlier would be lost)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                info = self.bus.session.info
                if list(info.peers_zid()) or list(info.routers_zid()):
                    return
            except Exception:  # noqa: BLE001 - older zenoh: just wait
                pass
            time.sleep(0.02)

    def port(self, i: int = 0) -> int:
        link = self.bridge.links[i]
        return link.port if hasattr(link, "port") and isinstance(link.port, int) else \
            link.sock.getsockname()[1]

    def close(self) -> None:
        if self.source is not None:
            self.source.stop()
        self.stop.set()
        self.thread.join(timeout=3.0)
        self.bus.close()
        self.bridge_bus.close()

    def __enter__(self) -> "BridgeHarness":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

