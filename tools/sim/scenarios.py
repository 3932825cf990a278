"""Scenarios: what the vehicle is asked to do (set-points or scripted thrust over time) and
which faults happen, each a function of (cfg, seed, duration_s).

Every run starts at rest, level, with the depth transducer exactly at the surface (the
drivers take the surface zero from the first second), held there for ``SURFACE_HOLD_S``.
The process model has no free surface (the vehicle is always fully submerged), so
"surfacing" means the autopilot brings the transducer back to 0.1 m.

- ``survey``: a lawnmower at 5 m: legs of 90 s at 0.35 m/s joined by 15 s cross legs,
  first leg on a seeded heading (10 minutes is the reference length; shorter runs are the
  start of it).
- ``manoeuvre``: heading steps +/-90 deg while diving to 3 m (the compass swing), a level
  leg, roll steps +/-15 deg, pitch steps +/-10 deg, scripted thrust steps (surge, heave,
  yaw), then surfacing; the six phases share the run's duration after the surface hold.
  The swing comes first as on a vehicle: until it turns, the hard iron across the field
  cannot be told from heading (docs/estimator.md, "The compass swing").
- ``survey_faults``: the survey (same seed: the same vehicle, noise and path) with every
  fault kind of tools/faults.py once, at fixed fractions of the run after 3 s.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ekf.quat import quat_from_euler
from ekf.state import make_state
from gateway.contract.config import Config
from tools.faults import Fault
from tools.sim.autopilot import SetPoint

SURFACE_HOLD_S = 2.0
SURVEY_DEPTH_M = 5.0
SURVEY_SPEED_M_S = 0.35
SURVEY_LEG_S = 90.0
SURVEY_CROSS_S = 15.0


@dataclass
class Scenario:
    name: str
    seed: int
    duration_s: float
    setpoint: Callable[[float], SetPoint]     # t (s from the start) -> what to hold
    x0: np.ndarray
    faults: list[Fault] = field(default_factory=list)
    description: str = ""


def surface_depth_m(cfg: Config) -> float:
    """Centre-of-mass depth (level) that puts the depth transducer at the surface."""
    return -float(cfg.sensors.depth.position_m[2])


def _rng(seed: int) -> np.random.Generator:
    # The scenario's own stream (tools/sim/run.py spawns the others from the same seed).
    return np.random.default_rng(np.random.SeedSequence([seed, 0x5CE4]))


def survey(cfg: Config, seed: int, duration_s: float = 600.0) -> Scenario:
    rng = _rng(seed)
    h0 = math.radians(float(rng.uniform(0.0, 360.0)))
    z_surf = surface_depth_m(cfg)
    period = 2 * (SURVEY_LEG_S + SURVEY_CROSS_S)

    def setpoint(t: float) -> SetPoint:
        if t < SURFACE_HOLD_S:
            return SetPoint(depth_m=z_surf, heading_rad=h0)
        s = (t - SURFACE_HOLD_S) % period
        # leg out, cross (+90), leg back (+180), cross (+90): a lawnmower stepping to starboard
        if s < SURVEY_LEG_S:
            h = h0
        elif s < SURVEY_LEG_S + SURVEY_CROSS_S:
            h = h0 + math.pi / 2
        elif s < 2 * SURVEY_LEG_S + SURVEY_CROSS_S:
            h = h0 + math.pi
        else:
            h = h0 + math.pi / 2
        return SetPoint(depth_m=SURVEY_DEPTH_M, heading_rad=_wrap(h), speed_m_s=SURVEY_SPEED_M_S)

    return Scenario("survey", seed, duration_s, setpoint, _x0(cfg, h0, z_surf),
                    description=f"lawnmower at {SURVEY_DEPTH_M} m, {SURVEY_SPEED_M_S} m/s, first leg {math.degrees(h0):.1f} deg")


def manoeuvre(cfg: Config, seed: int, duration_s: float = 300.0) -> Scenario:
    rng = _rng(seed)
    h0 = math.radians(float(rng.uniform(0.0, 360.0)))
    z_surf = surface_depth_m(cfg)
    phase_s = max(duration_s - SURFACE_HOLD_S, 6.0) / 6.0
    step_s = min(4.0, phase_s / 2.0)
    depth = 3.0
    thrust_steps = [(60, 60, 0, 0, 0), (0, 0, 30, 30, 30), (-40, -40, 0, 0, 0), (40, -40, 0, 0, 0),
                    (0, 0, -30, -30, -30), (0, 0, 0, 0, 0)]

    def setpoint(t: float) -> SetPoint:
        if t < SURFACE_HOLD_S:
            return SetPoint(depth_m=z_surf, heading_rad=h0)
        s = t - SURFACE_HOLD_S
        phase = min(int(s // phase_s), 5)
        within = s - phase * phase_s
        alt = 1.0 if int(within // step_s) % 2 == 0 else -1.0
        if phase == 0:
            return SetPoint(depth_m=depth, heading_rad=_wrap(h0 + alt * math.pi / 2), speed_m_s=0.2)
        if phase == 1:
            return SetPoint(depth_m=depth, heading_rad=h0, speed_m_s=0.2)
        if phase == 2:
            return SetPoint(depth_m=depth, heading_rad=h0, speed_m_s=0.2, roll_rad=alt * math.radians(15))
        if phase == 3:
            return SetPoint(depth_m=depth, heading_rad=h0, speed_m_s=0.2, pitch_rad=alt * math.radians(10))
        if phase == 4:
            k = int(within // step_s) % len(thrust_steps)
            return SetPoint(depth_m=depth, heading_rad=h0, demand_pct=thrust_steps[k])
        return SetPoint(depth_m=z_surf + 0.1, heading_rad=h0, speed_m_s=0.0)

    return Scenario("manoeuvre", seed, duration_s, setpoint, _x0(cfg, h0, z_surf),
                    description="heading steps while diving to 3 m; level; roll, pitch steps; thrust steps; surfacing")


def survey_faults(cfg: Config, seed: int, duration_s: float = 600.0) -> Scenario:
    sc = survey(cfg, seed, duration_s)
    start = 3.0
    span = max(duration_s - start, 1.0)

    def at(frac: float) -> float:
        return start + frac * span

    sc.faults = [
        Fault("can_drop", at(0.05), 0.08 * span, {"p": 0.05}),
        Fault("can_drop", at(0.135), 0.045, {"p": 1.0}),   # a burst: whole conversions lost (seq gap)
        Fault("can_reorder", at(0.15), 0.06 * span, {"p": 0.2}),
        Fault("adc_restart", at(0.24), 0.0, {"gap_s": 0.3}),
        Fault("ref_fault", at(0.30), max(0.3, 0.01 * span), {"vref_v": 2.40}),
        Fault("clipping", at(0.35), 0.03, {"accel_m_s2": [40.0, 0.0, 0.0]}),
        Fault("serial_corrupt", at(0.40), 0.10 * span, {"p_corrupt": 0.2, "p_truncate": 0.1}),
        Fault("tcm2_silent", at(0.53), max(1.5, 0.03 * span)),
        Fault("mag_disturbance", at(0.60), 0.08 * span, {"field_ned_ut": [0.0, 15.0, 0.0]}),
        Fault("depth_spike", at(0.70), 0.0, {"magnitude_m": 2.0}),
        Fault("depth_spike", at(0.73), 0.0, {"magnitude_m": -1.5}),
        Fault("depth_spike", at(0.76), 0.0, {"magnitude_m": 3.0}),
        Fault("thrusters_disabled", at(0.82), 0.08 * span),
    ]
    sc.name = "survey_faults"
    sc.description += "; every fault kind once"
    return sc


SCENARIOS: dict[str, Callable[[Config, int, float], Scenario]] = {
    "survey": survey,
    "manoeuvre": manoeuvre,
    "survey_faults": survey_faults,
    "arm_rig": lambda cfg, seed, duration_s: __import__("tools.sim.arm_rig", fromlist=["scenario"]).scenario(cfg, seed, duration_s),
}


def make(name: str, cfg: Config, seed: int, duration_s: float) -> Scenario:
    try:
        fn = SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; known: {', '.join(SCENARIOS)}") from None
    return fn(cfg, seed, duration_s)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _x0(cfg: Config, heading_rad: float, z_m: float) -> np.ndarray:
    return make_state(r=(0.0, 0.0, z_m), q=quat_from_euler(0.0, 0.0, heading_rad))
