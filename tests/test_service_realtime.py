"""SCHED_FIFO for the state's path (service.realtime_priority): the components marked
realtime run at the configured priority, their threads with them, the others and whatever
the hub starts at normal scheduling; where the priority is not allowed the process says so
and runs on."""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import textwrap
import threading
from pathlib import Path

import pytest

from gateway.contract.schema import DriverHealth
from gateway.services.service import components
from gateway.services.supervisor import Component, realtime_priority

from test_service_supervisor import _supervisor, _wait, hub  # noqa: F401  (the hub fixture)

REPO = Path(__file__).resolve().parents[1]


def _fifo_allowed() -> bool:
    """Whether this process may use SCHED_FIFO (root, or RLIMIT_RTPRIO), tried in a child."""
    code = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    return subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


needs_fifo = pytest.mark.skipif(not hasattr(os, "SCHED_FIFO") or not _fifo_allowed(),
                                reason="SCHED_FIFO not allowed here (no root, no RLIMIT_RTPRIO)")


def _run(code: str, **kw) -> list[str]:
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                       timeout=60, cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)), **kw)
    assert r.returncode == 0, r.stderr
    return r.stdout.split()


def test_the_state_path_is_marked_realtime_and_the_world_is_not():
    args = argparse.Namespace(sim=True, without=[], record="rec", scenario=None, seed=1)
    marked = {c.name: c.realtime for c in components(args, Path(tempfile.mkdtemp()))}
    assert marked == {"recorder": None, "estimator": 0, "bridge": 0, "can": 0, "world": 1, "tcm2": 0}
    assert [realtime_priority(10, b) for b in (None, 0, 1, 12)] == [0, 10, 9, 1]
    assert [realtime_priority(0, b) for b in (None, 0, 1)] == [0, 0, 0]


@needs_fifo
def test_set_realtime_sets_fifo_for_the_thread_and_zero_leaves_it_alone():
    out = _run("""
        import os
        from gateway.services.supervisor import set_realtime
        print(os.sched_getscheduler(0), set_realtime(0) == "", os.sched_getscheduler(0))
        print(set_realtime(7) == "", os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    """)
    other, fifo = str(os.SCHED_OTHER), str(os.SCHED_FIFO)
    assert out[:3] == [other, "True", other]             # 0: left alone
    assert out[3:6] == ["True", fifo, "7"]


@needs_fifo
def test_refused_priority_is_reported_and_the_process_runs_on():
    out = _run("""
        import os, resource
        from gateway.services.supervisor import set_realtime
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
        os.setgid(65534); os.setuid(65534)   # no root: RLIMIT_RTPRIO 0 refuses any FIFO priority
        why = set_realtime(5)
        print(os.sched_getscheduler(0), "not allowed" in why, why.endswith("normal scheduling"))
    """)
    assert out == [str(os.SCHED_OTHER), "True", "True"]


@needs_fifo
def test_realtime_components_run_at_the_priority_with_their_threads(cfg, hub):  # noqa: F811
    seen: dict[str, dict] = {}
    hub[0].subscribe(DriverHealth, lambda m: seen.setdefault(m.driver, m.extra))
    sup = _supervisor(cfg, hub, [Component("fast", "service_components:scheduling", {"name": "fast"}, realtime=0),
                                 Component("behind", "service_components:scheduling", {"name": "behind"},
                                           realtime=1),
                                 Component("slow", "service_components:scheduling", {"name": "slow"})],
                      realtime_priority=9)
    stop = threading.Event()
    t = threading.Thread(target=sup.run, args=(stop,))
    t.start()
    try:
        assert _wait(lambda: len(seen) == 3, 30), seen
    finally:
        stop.set()
        t.join(5)
    assert seen["fast"] == {"policy": os.SCHED_FIFO, "priority": 9, "thread_policy": os.SCHED_FIFO,
                            "thread_priority": 9}
    assert seen["behind"] == {"policy": os.SCHED_FIFO, "priority": 8, "thread_policy": os.SCHED_FIFO,
                              "thread_priority": 8}
    assert seen["slow"] == {"policy": os.SCHED_OTHER, "priority": 0, "thread_policy": os.SCHED_OTHER,
                            "thread_priority": 0}
    assert os.sched_getscheduler(0) == os.SCHED_OTHER    # the test's own process untouched


@needs_fifo
def test_the_fusion_worker_goes_behind_the_threads_that_publish_the_state():
    out = _run("""
        import os, threading
        from gateway.services.supervisor import set_realtime
        from gateway.services.estimator_service import _fusion_behind_the_path
        set_realtime(10)
        started = threading.Event(); done = threading.Event(); seen = []
        def zenoh_like():
            started.set(); done.wait(); seen.append(os.sched_getparam(0).sched_priority)
        t = threading.Thread(target=zenoh_like); t.start(); started.wait()
        _fusion_behind_the_path()
        done.set(); t.join()
        print(os.sched_getparam(0).sched_priority, seen[0])
    """)
    assert out == ["9", "10"]
