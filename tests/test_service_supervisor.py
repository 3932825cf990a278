"""The supervisor with stand-in components (tests/service_components.py) in real processes:
restarts with back-off, a SIGKILLed component comes back and its data resumes, the
others keep running, and stop is bounded even for a component that ignores SIGTERM."""
from __future__ import annotations

import dataclasses
import os
import signal
import tempfile
import threading
import time
from pathlib import Path

import pytest

from gateway.contract.bus import Bus
from gateway.contract.schema import DriverHealth
from gateway.contract.service_kinds import ServiceEvent, ServiceHealth
from gateway.services.supervisor import Component, Supervisor

TESTS = Path(__file__).resolve().parent


@pytest.fixture
def hub(cfg):
    d = tempfile.mkdtemp(prefix="kambara-test-")
    ep = f"unixsock-stream/{d}/hub.sock"
    bus = Bus.open(cfg.zenoh, listen=[ep])
    yield bus, ep
    bus.close()


def _supervisor(cfg, hub, comps, **svc):
    bus, ep = hub
    from gateway.contract.config import load_raw
    service = dataclasses.replace(cfg.service, **svc)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))
    return Supervisor(comps, config_tables=load_raw(cfg.source), config_source=cfg.source,
                      hub_endpoint=ep, child_zenoh_extra={}, service_cfg=service, log_format="text",
                      publish=bus.publish, env=env)


class Collector:
    def __init__(self, bus):
        self.health: list[tuple[float, DriverHealth]] = []
        self.service: list[ServiceHealth] = []
        self.events: list[ServiceEvent] = []
        bus.subscribe(DriverHealth, lambda m: self.health.append((time.monotonic(), m)))
        bus.subscribe(ServiceHealth, self.service.append)
        bus.subscribe(ServiceEvent, self.events.append)


def _wait(pred, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return False


def test_crash_restarts_with_backoff_while_others_run(cfg, hub):
    col = Collector(hub[0])
    sup = _supervisor(cfg, hub, [Component("steady", "service_components:ticker", {"name": "steady"}),
                                 Component("flaky", "service_components:crasher", {"after_s": 0.2})],
                      restart_backoff_s=0.1, restart_backoff_max_s=0.4, restart_stable_s=30.0)
    stop = threading.Event()
    t = threading.Thread(target=sup.run, args=(stop,))
    t.start()
    try:
        assert _wait(lambda: sum(e.event == "exited" and e.component == "flaky" for e in sup.events) >= 4, 25)
    finally:
        stop.set()
        t.join(5)
    exits = [e for e in sup.events if e.component == "flaky" and e.event == "exited"]
    assert all(e.exit_code == 1 and e.severity == 3 for e in exits)           # raised -> code 1, MAV error
    assert [e.text.rsplit("retry ", 1)[1] for e in exits[:4]] == ["0.1s", "0.2s", "0.4s", "0.4s"]
    starts = [e for e in sup.events if e.component == "flaky" and e.event == "started"]
    for ex, st in zip(exits[:3], starts[1:4]):    # each restart waited its back-off
        delay = st.t_s - ex.t_s
        assert float(ex.text.rsplit("retry ", 1)[1][:-1]) - 0.02 <= delay < 1.0
    assert all(len(e.text) <= 50 for e in sup.events)                       # one STATUSTEXT each
    # The steady component was never restarted and published all along.
    steady = [m for _, m in col.health if m.driver == "steady"]
    assert {m.extra["pid"] for m in steady} and len({m.extra["pid"] for m in steady}) == 1
    assert not [e for e in sup.events if e.component == "steady" and e.event == "exited"]
    gaps = [b - a for (a, m1), (b, m2) in zip(col.health, col.health[1:])
            if m1.driver == m2.driver == "steady"]
    assert max(gaps) < 0.5
    assert col.events and col.service                                      # reported on Zenoh too
    assert sup.children["flaky"].restarts >= 4 and sup.children["steady"].restarts == 0
    assert max(h.components["flaky"]["restarts"] for h in col.service) >= 1
    assert all(h.components["steady"]["restarts"] == 0 for h in col.service)


def test_killed_component_comes_back_and_data_resumes(cfg, hub):
    col = Collector(hub[0])
    sup = _supervisor(cfg, hub, [Component("a", "service_components:ticker", {"name": "a"}),
                                 Component("b", "service_components:ticker", {"name": "b"})],
                      restart_backoff_s=0.2)
    stop = threading.Event()
    t = threading.Thread(target=sup.run, args=(stop,))
    t.start()
    try:
        assert _wait(lambda: any(m.driver == "a" for _, m in col.health), 20)
        pid = sup.health().components["a"]["pid"]
        os.kill(pid, signal.SIGKILL)
        t_kill = time.monotonic()
        assert _wait(lambda: any(m.driver == "a" and m.extra["pid"] != pid and t > t_kill
                                 for t, m in col.health), 20)
        b_after = [t for t, m in col.health if m.driver == "b" and t > t_kill]
    finally:
        stop.set()
        t.join(5)
    ev = [e for e in sup.events if e.component == "a" and e.event == "exited"]
    assert len(ev) == 1 and ev[0].exit_code == -signal.SIGKILL and "signal 9" in ev[0].text
    assert sup.children["a"].restarts == 1 and sup.children["b"].restarts == 0
    assert len(b_after) >= 10                     # b published through a's death and restart


def test_stop_is_bounded_and_reports_the_killed(cfg, hub):
    sup = _supervisor(cfg, hub, [Component("ok", "service_components:ticker"),
                                 Component("wedged", "service_components:stubborn")],
                      stop_timeout_s=0.5)
    stop = threading.Event()
    t = threading.Thread(target=sup.run, args=(stop,))
    t.start()
    try:
        assert _wait(lambda: all(c["pid"] for c in sup.health().components.values()), 20)
        time.sleep(1.5)  # let the children import and install their handlers
    finally:
        t0 = time.monotonic()
        stop.set()
        t.join(5)
        elapsed = time.monotonic() - t0
    assert elapsed < 0.5 + 0.4
    assert sup.clean_stop is False
    assert [e.component for e in sup.events if e.event == "killed"] == ["wedged"]
    assert sup.children["ok"].last_exit == 0 and sup.children["wedged"].last_exit == -signal.SIGKILL


def test_a_stopped_component_is_caught_as_hung_and_restarted(cfg, hub):
    """SIGSTOP (a hang: the process is there, its output is not). A 50 Hz component is
    killed within 2 s and publishing again within 3 s; a 1 Hz one (health only) is never
    mistaken for hung, and caught within service.hang_s once it is stopped."""
    bus, _ = hub
    col = Collector(bus)
    sup = _supervisor(cfg, hub, [
        Component("a", "service_components:ticker", {"name": "a"}, progress_keys=("health/a",)),
        Component("slow", "service_components:ticker", {"name": "slow", "rate_hz": 1.0},
                  progress_keys=("health/slow",))], restart_backoff_s=0.2)
    stop = threading.Event()
    t = threading.Thread(target=sup.run, args=(stop,))
    t.start()
    stopped = []

    def stop_and_catch(name: str) -> tuple[int, float, float]:
        """SIGSTOP the component: (its pid, when it stopped, when the supervisor said hung)."""
        pid = sup.health().components[name]["pid"]
        os.kill(pid, signal.SIGSTOP)
        stopped.append(pid)
        t_stop = time.monotonic()
        assert _wait(lambda: any(e.event == "hung" and e.component == name for e in sup.events), 5)
        return pid, t_stop, time.monotonic()

    try:
        assert _wait(lambda: sum(m.driver == "slow" for _, m in col.health) >= 5, 20)   # 5 s at 1 Hz
        assert not [e for e in sup.events if e.event == "hung"]
        pid, t_stop, t_hung = stop_and_catch("a")
        assert _wait(lambda: any(m.driver == "a" and m.extra["pid"] != pid and t > t_stop
                                 for t, m in col.health), 5)
        t_back = min(t for t, m in col.health if m.driver == "a" and m.extra["pid"] != pid and t > t_stop)
        _, t_slow, t_slow_hung = stop_and_catch("slow")
    finally:
        stop.set()
        t.join(5)
        for p in stopped:   # a stopped process left over would never die on SIGTERM
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass
    (ev,) = [e for e in sup.events if e.event == "hung" and e.component == "a"]
    assert ev.severity == 3 and ev.exit_code == -signal.SIGKILL and len(ev.text) <= 50
    assert t_hung - t_stop < 2.0, t_hung - t_stop
    assert t_back - t_stop < 3.0, t_back - t_stop
    # silent hang_s after its last report, which came up to 1 s before the stop
    assert cfg.service.hang_s - 1.1 < t_slow_hung - t_slow < cfg.service.hang_s + 0.3
    assert sup.children["a"].hangs == 1 and sup.health().components["a"]["hangs"] == 1


def _ppid(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def test_forked_components_restart_within_a_second_and_alone(cfg, hub):
    """With the fork server (service.fork_server): components are its children, a SIGKILLed
    one is forked again and publishes within 1 s of its restart while the other goes on; when
    the server itself dies its children go with it and come back as new interpreters."""
    col = Collector(hub[0])
    sup = _supervisor(cfg, hub, [Component("a", "service_components:ticker", {"name": "a"}),
                                 Component("b", "service_components:ticker", {"name": "b"})],
                      restart_backoff_s=0.2)
    stop = threading.Event()
    sup.start_fork_server(stop)
    server = sup._fork._proc.pid
    t = threading.Thread(target=sup.run, args=(stop,))
    t.start()
    try:
        assert _wait(lambda: {m.driver for _, m in col.health} >= {"a", "b"}, 20)
        pids = {n: c["pid"] for n, c in sup.health().components.items()}
        assert all(_ppid(p) == server for p in pids.values())
        os.kill(pids["a"], signal.SIGKILL)
        t_kill = time.monotonic()
        assert _wait(lambda: any(m.driver == "a" and m.extra["pid"] != pids["a"] and t > t_kill
                                 for t, m in col.health), 5)
        back = min(t for t, m in col.health if m.driver == "a" and m.extra["pid"] != pids["a"] and t > t_kill)
        new_a = sup.health().components["a"]["pid"]
        assert _ppid(new_a) == server
        assert back - t_kill < 0.2 + 1.0          # the back-off, then at most a second
        b_during = [t for t, m in col.health if m.driver == "b" and t_kill < t < back]
        assert len(b_during) >= 0.5 * (back - t_kill) * 50 and sup.children["b"].restarts == 0
        os.kill(server, signal.SIGKILL)
        t_server = time.monotonic()
        assert _wait(lambda: all(c["pid"] and c["pid"] not in (new_a, pids["b"])
                                 for c in sup.health().components.values()), 10)
        assert _wait(lambda: {m.driver for t, m in col.health if t > t_server + 0.5} >= {"a", "b"}, 20)
        assert all(_ppid(c["pid"]) == os.getpid() for c in sup.health().components.values())
    finally:
        stop.set()
        t.join(5)
    assert not t.is_alive()
