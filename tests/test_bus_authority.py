"""Who may change parameters on the bus: the hub's Zenoh access control lets only the
bridge's session put on <prefix>/params (every other component, and anything on the tether,
is refused, whatever Zenoh id it claims), and the estimator takes only the MAVLink
parameters' keys."""
from __future__ import annotations

import tempfile
import time

from conftest import free_port
from gateway.contract.bus import Bus
from gateway.services.estimator_service import EstimatorService
from gateway.contract.service_kinds import ParamChange
from gateway.services.service import bus_authority
from gateway.services.supervisor import Component


def _change(key: str, name: str, value: float) -> ParamChange:
    return ParamChange(t_s=time.time(), name=name, key=key, value=value, previous=0.0, source="test",
                       persisted=False)


def test_only_the_bridge_may_put_parameter_changes(cfg):
    comps = [Component(n, "x:y") for n in ("estimator", "bridge", "can")]
    acl = bus_authority(cfg.zenoh.prefix, comps)
    zid = {c.name: c.zenoh_extra["id"] for c in comps}
    assert len(set(zid.values())) == 3
    sock = f"unixsock-stream/{tempfile.mkdtemp(prefix='kambara-test-')}/hub.sock"
    tcp = f"tcp/127.0.0.1:{free_port()}"
    hub = Bus.open(cfg.zenoh, listen=[sock, tcp], extra={"access_control": acl})
    got = []
    hub.subscribe(ParamChange, got.append)
    sessions = {name: Bus.open(cfg.zenoh, mode="client", connect=[sock], listen=[], extra={"id": z})
                for name, z in zid.items()}
    sessions["tether"] = Bus.open(cfg.zenoh, mode="client", connect=[tcp], listen=[])
    sessions["tether as bridge"] = Bus.open(cfg.zenoh, mode="client", connect=[tcp], listen=[],
                                            extra={"id": "%x" % (int(zid["bridge"], 16) ^ 1)})
    try:
        time.sleep(0.5)
        for name, bus in sessions.items():
            bus.publish(_change("estimator.gate_probability", "KMB_EST_GATE_P", 0.999))
            bus.publish(_change("vehicle.mass_kg", name, 1.0))
        time.sleep(0.5)
        assert [(m.key, m.name) for m in got] == [("estimator.gate_probability", "KMB_EST_GATE_P"),
                                                  ("vehicle.mass_kg", "bridge")]
        # everything else still flows from everyone
        seen = []
        sub = hub.session.declare_subscriber(f"{hub.prefix}/x/**", lambda s: seen.append(str(s.key_expr)))
        for name, bus in sessions.items():
            bus.session.put(f"{bus.prefix}/x/{name.replace(' ', '_')}", b"1")
        time.sleep(0.5)
        assert len(seen) == len(sessions)
        sub.undeclare()
    finally:
        for bus in sessions.values():
            bus.close()
        hub.close()


class _Bus:
    def publish(self, msg, **names):
        pass


def test_the_estimator_takes_only_mavlink_parameters(cfg):
    svc = EstimatorService(cfg, _Bus())
    svc.apply_param(_change("vehicle.mass_kg", "KMB_MASS", 1.0))
    svc.apply_param(_change("vehicle.mass_kg", "KMB_EST_GATE_P", 1.0))   # a name that is not its key's
    assert svc.cfg.vehicle.mass_kg == 118.0 and svc.params_applied == 0
    assert svc.rejections.counts["params/not_a_mavlink_parameter"] == 2
    svc.apply_param(_change("estimator.gate_probability", "KMB_EST_GATE_P", 0.999))
    assert svc.cfg.estimator.gate_probability == 0.999 and svc.params_applied == 1
