"""A vehicle with every lever arm and mounting drawn at random, for the model and kernel
tests: the nominal Kambara has y = 0 in every sensor's position, so a sign error in any
y term of a model or its Jacobian would otherwise pass."""
from __future__ import annotations

import dataclasses

import numpy as np

from ekf.quat import quat_from_euler, quat_to_rot


def _offset(rng, scale_m: float) -> np.ndarray:
    """A position with every component at least 5 cm from zero, either sign."""
    return rng.choice([-1.0, 1.0], 3) * rng.uniform(0.05, scale_m, 3)


def random_geometry(cfg, seed: int = 0):
    """``cfg`` with the MotionPak lever arm, the depth transducer's and the TCM2's positions,
    the TCM2's mounting rotation, the centre of buoyancy and each thruster's position and
    direction drawn at random (seeded)."""
    rng = np.random.default_rng(seed)
    sen = cfg.sensors
    mounting = quat_to_rot(quat_from_euler(*rng.uniform(-0.2, 0.2, 2), rng.uniform(-np.pi, np.pi)))
    sensors = dataclasses.replace(
        sen,
        motionpak=dataclasses.replace(sen.motionpak, lever_arm_m=_offset(rng, 0.4)),
        depth=dataclasses.replace(sen.depth, position_m=_offset(rng, 0.4)),
        tcm2=dataclasses.replace(sen.tcm2, position_m=_offset(rng, 0.4), rotation_body_from_module=mounting))
    units = []
    for u in cfg.thrusters.unit:
        d = np.asarray(u.direction, dtype=float) + rng.normal(0.0, 0.15, 3)
        units.append(dataclasses.replace(u, position_m=np.asarray(u.position_m, dtype=float) + _offset(rng, 0.1),
                                         direction=d / np.linalg.norm(d)))
    thrusters = dataclasses.replace(cfg.thrusters, unit=type(cfg.thrusters.unit)(units))
    vehicle = dataclasses.replace(cfg.vehicle, centre_of_buoyancy_m=_offset(rng, 0.08))
    return cfg.replace(sensors=sensors, thrusters=thrusters, vehicle=vehicle)
