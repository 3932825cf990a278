"""A simulated estimator on Zenoh: a smooth, self-consistent trajectory as VehicleState.

Stands in for the estimator (gateway.services.estimator_service) in the MAVLink bridge's tests, bench and
``kambara bridge --fake-state``: the same kinds on the same keys (``state`` at ``rate_hz``,
``estimator/health`` at 1 Hz) and, with ``samples=True``, consistent MotionPak / depth / TCM2 /
thrust samples and DriverHealth, so that every MAVLink message has its source.

The trajectory (t in s from the start): a horizontal circle of radius R at speed U, heading
along the track, depth oscillating about d0, small roll and pitch oscillations:

    north = R sin(w t), east = R (1 - cos(w t)), w = U / R      psi = w t (true heading)
    depth = d0 + A sin(2 pi t / Tz)       phi = a_r sin(2 pi t / Tr),  theta = a_p sin(2 pi t / Tp)

body velocity v_B = R(q)^T v_NED, body rates from the Z-Y-X Euler rates
(p = phi' - psi' sin theta, q = theta' cos phi + psi' sin phi cos theta,
r = psi' cos phi cos theta - theta' sin phi), specific force f_B = R^T (a_NED - g_NED).
"""
from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from ekf.quat import quat_from_euler, quat_to_rot
from tools.emulators.background import BackgroundThread
from gateway.contract.config import Config
from gateway.contract.schema import (DepthSample, DriverHealth, EstimatorHealth, MotionPakSample, Tcm2Sample,
                            ThrustSample, VehicleState)

log = logging.getLogger(__name__)

G0 = 9.80665
EXCITATION_V = 10.0     # a plausible transducer excitation for the fake depth samples


@dataclass(frozen=True)
class Trajectory:
    radius_m: float = 10.0
    speed_m_s: float = 0.5
    depth0_m: float = 2.0
    depth_amp_m: float = 1.0
    depth_period_s: float = 60.0
    roll_amp_deg: float = 2.0
    roll_period_s: float = 7.0
    pitch_amp_deg: float = 3.0
    pitch_period_s: float = 11.0

    def at(self, t: float) -> dict:
        w = self.speed_m_s / self.radius_m
        kz, kr, kp = (2 * math.pi / self.depth_period_s, 2 * math.pi / self.roll_period_s,
                      2 * math.pi / self.pitch_period_s)
        ar, ap = math.radians(self.roll_amp_deg), math.radians(self.pitch_amp_deg)
        phi, theta, psi = ar * math.sin(kr * t), ap * math.sin(kp * t), w * t
        dphi, dtheta, dpsi = ar * kr * math.cos(kr * t), ap * kp * math.cos(kp * t), w
        pos = np.array([self.radius_m * math.sin(w * t), self.radius_m * (1 - math.cos(w * t)),
                        self.depth0_m + self.depth_amp_m * math.sin(kz * t)])
        v_ned = np.array([self.speed_m_s * math.cos(w * t), self.speed_m_s * math.sin(w * t),
                          self.depth_amp_m * kz * math.cos(kz * t)])
        a_ned = np.array([-self.speed_m_s * w * math.sin(w * t), self.speed_m_s * w * math.cos(w * t),
                          -self.depth_amp_m * kz * kz * math.sin(kz * t)])
        q = quat_from_euler(phi, theta, psi)
        R = quat_to_rot(q)
        rates = np.array([dphi - dpsi * math.sin(theta),
                          dtheta * math.cos(phi) + dpsi * math.sin(phi) * math.cos(theta),
                          dpsi * math.cos(phi) * math.cos(theta) - dtheta * math.sin(phi)])
        return {"pos": pos, "q": q, "R": R, "euler": (phi, theta, psi), "v_body": R.T @ v_ned,
                "v_ned": v_ned, "rates": rates, "f_body": R.T @ (a_ned - np.array([0.0, 0.0, G0]))}


class StateSource(BackgroundThread):
    """Publishes the trajectory on a Bus from its own thread (start/stop), or step by step."""

    def __init__(self, cfg: Config, bus, *, rate_hz: float = 100.0, samples: bool = True,
                 trajectory: Trajectory | None = None, mode: str = "model"):
        self.cfg, self.bus, self.rate_hz, self.samples = cfg, bus, rate_hz, samples
        self.traj = trajectory or Trajectory()
        self.mode = mode
        self.resets = 0
        self.last_reset_reason = ""
        self.published = 0
        self.t0 = time.time()
        self._init_thread("state-source")
        self._n = 0
        self.silent: set[str] = set()   # sensors to stop publishing (tests of "sensor lost")
        self.compass = "ok"             # the estimator health's compass guard state
        self.thrusters_enabled = True   # THRUST_CMD's enable (the HEARTBEAT's "armed")

    # ------------------------------------------------------------------ messages

    def state(self, t: float) -> VehicleState:
        k = self.traj.at(t)
        phi, theta, psi = k["euler"]
        sd_h = 0.1 + 0.001 * t       # dead reckoning: horizontal uncertainty grows
        return VehicleState(
            t_s=self.t0 + t, position_ned_m=k["pos"].tolist(), quaternion_wxyz=k["q"].tolist(),
            euler_rad=[phi, theta, math.remainder(psi, 2.0 * math.pi)],
            velocity_body_m_s=k["v_body"].tolist(), rate_body_rad_s=k["rates"].tolist(),
            temperature_c=20.0 + 0.01 * t, sd_position_m=[sd_h, sd_h, 0.01],
            sd_euler_rad=[math.radians(0.1), math.radians(0.1), math.radians(0.5)],
            sd_velocity_body_m_s=[0.02, 0.02, 0.02], sd_rate_body_rad_s=[0.001, 0.001, 0.001], mode=self.mode)

    def publish_at(self, t: float) -> VehicleState:
        """Publish everything due at step time t (called at rate_hz)."""
        n = self._n
        self._n += 1
        st = self.state(t)
        self.bus.publish(st)
        self.published += 1
        per_s = max(1, int(round(self.rate_hz)))
        if self.samples:
            k = self.traj.at(t)
            if "motionpak" not in self.silent:
                self.bus.publish(MotionPakSample(
                    self.t0 + t, n % 256, k["rates"].tolist(), k["f_body"].tolist(), st.temperature_c, 2.5,
                    [False] * 3, [False] * 3, True, False))
            if n % max(1, per_s // 20) == 0 and "depth" not in self.silent:
                depth = float(k["pos"][2])
                self.bus.publish(DepthSample(self.t0 + t, (n // max(1, per_s // 20)) % 256, depth,
                                             depth * self.cfg.vehicle.water_density_kg_m3 * G0, EXCITATION_V, True))
            if n % max(1, per_s // 10) == 0 and "tcm2" not in self.silent:
                field = (k["R"].T @ self.cfg.site.field_ned_ut).tolist()
                roll, pitch, yaw = st.euler_rad
                heading = (yaw - math.radians(self.cfg.site.declination_deg)) % (2.0 * math.pi)
                self.bus.publish(Tcm2Sample(self.t0 + t, heading, pitch, roll, field, st.temperature_c))
            if n % max(1, per_s // 20) == 0:
                self.bus.publish(ThrustSample(self.t0 + t, n % 256, [20, 20, 0, 0, 0], [8.0, 8.0, 0, 0, 0],
                                              self.thrusters_enabled, False))
        if n % per_s == 0:
            self.bus.publish(EstimatorHealth(
                time.time(), self.mode, {"motionpak": 0.1, "depth": 0.2, "tcm2": 0.3},
                {"motionpak": n, "depth": n // 5, "tcm2": n // 10}, {"motionpak": 0, "depth": 0, "tcm2": 0},
                0, self.resets, {s: s not in self.silent for s in ("motionpak", "depth", "tcm2")},
                self.last_reset_reason, compass=self.compass))
            if self.samples:
                for drv in ("can", "tcm2"):
                    self.bus.publish(DriverHealth(time.time(), drv, True, n, n, 0, {}), name=drv)
        return st

    # ------------------------------------------------------------------ thread

    def run(self, stop: threading.Event) -> None:
        period = 1.0 / self.rate_hz
        start = time.monotonic()
        k = 0
        while not stop.is_set():
            due = start + k * period
            delay = due - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            elif delay < -1.0:       # fell far behind (a suspended process): skip ahead
                k = int((time.monotonic() - start) / period)
                continue
            try:
                self.publish_at(k * period)
            except Exception as e:  # noqa: BLE001 - a closed session at shutdown
                if stop.is_set():
                    return
                log.warning("state source: %s", e)
            k += 1

    def _run(self) -> None:  # start()/stop(): tools.emulators.background
        self.run(self._stop)


def main(argv: list[str] | None = None) -> int:
    from gateway.contract.bus import Bus
    from gateway.contract.config import load_config

    ap = argparse.ArgumentParser(description="publish a simulated vehicle state on Zenoh")
    ap.add_argument("--config", default=None)
    ap.add_argument("--connect", action="append", default=None, help="Zenoh endpoint to connect to")
    ap.add_argument("--listen", action="append", default=None, help="Zenoh endpoint to listen on")
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--no-samples", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    cfg = load_config(args.config)
    bus = Bus.open(cfg.zenoh, connect=args.connect, listen=args.listen)
    src = StateSource(cfg, bus, rate_hz=args.rate, samples=not args.no_samples)
    stop = threading.Event()
    try:
        src.run(stop)
    except KeyboardInterrupt:
        pass
    finally:
        bus.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
