"""The simulated Kambara end to end: scenario -> autopilot -> truth vehicle -> sensors ->
ICD frames and TCM2 words -> faults -> time-ordered events.

Clocks (all in the captures' absolute seconds, ``t0_s`` + run time):
- truth: every 1/rate_hz (500 Hz by default);
- ADC1 conversions at 100 Hz on the truth grid; the frames are received at sample time +
  MotionPak latency (configuration), 0.25 ms apart; DEPTH on seq % 5 == 0;
- THRUST_CMD at 20 Hz, 4 ms after a conversion slot (the autopilot's command takes effect
  at its send time); ADC1_HEARTBEAT at 1 Hz, 6 ms after a slot; boot-up (0x00) at the start
  and after a restart;
- TCM2 samples at its configured rate, 20 ms after a slot; the event time is the end of the
  line: sample time + (len(line) + 2) * 10 / 9600 s.

Random streams are spawned from the seed per purpose (truth parameters, temperature, sensors,
TCM2, faults), so a fault plan does not change the vehicle or its noise.
"""
from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from gateway.contract import icd
from gateway.contract.config import Config, load_config
from tools.emulators.frames import (FRAME_SPACING_S, encode_conversion, encode_heartbeat, encode_thrust,
                                    tcm2_end_of_line_s, tcm2_line)
from tools.faults import KINDS, Fault, FaultInjector
from tools.sim.autopilot import Autopilot
from tools.sim.scenarios import Scenario, make
from tools.sim.sensors import MotionPakAdc, Tcm2Module
from tools.sim.truth import MIN_RATE_HZ, Perturbation, TemperatureProfile, TruthParams, TruthVehicle, perturb

T0_S = 1_700_000_000.0      # capture epoch (the ICD's example era); truth.csv uses the same clock
COMMAND_RATE_HZ = 20.0      # THRUST_CMD period 50 ms (ICD section 1)
HEARTBEAT_RATE_HZ = 1.0
COMMAND_PHASE_S = 0.004
HEARTBEAT_PHASE_S = 0.006
TCM2_PHASE_S = 0.020


@dataclass
class SimOutput:
    scenario: str
    seed: int
    duration_s: float
    t0_s: float
    events: list                      # ("can", t, can.Message) | ("tcm2", t_eol, Tcm2Reading, text)
    truth: list                       # rows t,x,y,z,qw,qx,qy,qz,u,v,w,p,q,r
    faults: list                      # (t, kind, detail) in time order
    fault_log: list                   # the same as dicts (faults.json "log")
    counts: dict
    params: TruthParams

    def can_messages(self):
        return [e[2] for e in self.events if e[0] == "can"]

    def tcm2_lines(self):
        return [(e[1], e[3]) for e in self.events if e[0] == "tcm2"]

    def faults_json(self) -> dict:
        return {"scenario": self.scenario, "seed": self.seed, "duration_s": self.duration_s, "t0_s": self.t0_s,
                "log": self.fault_log, "counts": self.counts}


class Simulation:
    """One run; ``events()`` yields events in time order as the truth advances (the streaming
    form for live emulators). ``truth``, ``injector.log`` and ``counts`` fill as it goes and
    are complete once ``events()`` is exhausted."""

    def __init__(self, scenario: str | Scenario, seed: int = 0, duration_s: float | None = 60.0,
                 cfg: Config | None = None, *, t0_s: float = T0_S, rate_hz: float = MIN_RATE_HZ,
                 truth_rate_hz: float = 100.0, perturbation: Perturbation | None = None,
                 faults: list[Fault] | None = None, extra_faults: list[Fault] | None = None,
                 disabled_kinds: tuple[str, ...] = (),
                 keep_truth: bool = True, on_truth: Callable[[list], None] | None = None, method: str = "rk4"):
        self.cfg = cfg or load_config()
        dur = math.inf if duration_s is None else float(duration_s)
        self.scenario = scenario if isinstance(scenario, Scenario) else make(
            scenario, self.cfg, seed, dur if math.isfinite(dur) else 600.0)
        self.seed, self.duration_s, self.t0_s = seed, dur, t0_s
        mp_rate = self.cfg.sensors.motionpak.rate_hz
        self.k_adc = _ratio(rate_hz, mp_rate, "MotionPak rate")
        self.k_cmd = _ratio(rate_hz, COMMAND_RATE_HZ, "THRUST_CMD rate")
        self.k_hb = _ratio(rate_hz, HEARTBEAT_RATE_HZ, "heartbeat rate")
        self.k_tcm = _ratio(rate_hz, self.cfg.sensors.tcm2.rate_hz, "TCM2 rate")
        self.k_truth = _ratio(rate_hz, truth_rate_hz, "truth output rate")
        self.dt = 1.0 / rate_hz
        self.rate_hz = rate_hz
        ss = np.random.SeedSequence(seed)
        r_params, r_temp, r_adc, r_tcm, r_fault, r_dist = (np.random.default_rng(s) for s in ss.spawn(6))
        self.params = perturb(self.cfg, r_params, Perturbation() if perturbation is None else perturbation)
        self.temperature = TemperatureProfile(r_temp)
        x0 = np.array(self.scenario.x0, dtype=float)
        x0[13] = self.temperature(0.0)
        self.vehicle = TruthVehicle(self.params, x0, rate_hz, method, r_dist)
        self.autopilot = Autopilot(self.cfg)
        self.adc = MotionPakAdc(self.cfg, self.params, r_adc)
        self.tcm2 = Tcm2Module(self.cfg, self.params, r_tcm)
        plan = list(self.scenario.faults if faults is None else faults) + list(extra_faults or [])
        unknown = set(disabled_kinds) - set(KINDS)
        if unknown:
            raise ValueError(f"unknown fault kind(s) {sorted(unknown)}; known: {', '.join(KINDS)}")
        for f in plan:
            if f.kind in disabled_kinds:
                f.enabled = False  # switched off: neither applied nor logged
        self.injector = FaultInjector(plan, r_fault, t0_s)
        self.keep_truth, self.on_truth = keep_truth, on_truth
        self.truth: list = []

    @property
    def counts(self) -> dict:
        return self.injector.counts

    def events(self) -> Iterator[tuple]:
        cfg, inj = self.cfg, self.injector
        latency = cfg.sensors.motionpak.latency_s
        heap: list = []
        order = itertools.count()

        def push(ev):
            heapq.heappush(heap, (ev[1], next(order), ev))

        def send(msgs, t_rel, **kw):
            for m in inj.can_deliver(msgs, t_rel, **kw):
                push(("can", m.timestamp, m))

        ph_cmd = int(round(COMMAND_PHASE_S * self.rate_hz))
        ph_hb = int(round(HEARTBEAT_PHASE_S * self.rate_hz))
        ph_tcm = int(round(TCM2_PHASE_S * self.rate_hz))
        n_steps = math.inf if not math.isfinite(self.duration_s) else int(round(self.duration_s * self.rate_hz))
        seq, first, thrust_seq = 0, True, 0
        cmd_dt = 1.0 / COMMAND_RATE_HZ
        send([encode_heartbeat(self.t0_s, icd.NMT_BOOT_UP)], 0.0)
        veh = self.vehicle
        nd = veh.nu_dot()
        k_cmd, k_adc, k_hb, k_tcm, k_truth = self.k_cmd, self.k_adc, self.k_hb, self.k_tcm, self.k_truth
        dt, t0, heappop = self.dt, self.t0_s, heapq.heappop
        # The TCM2's clock runs free of the ADC's, off by its ppm (on the truth grid's steps).
        tcm_period = k_tcm * (1.0 + self.params.extras.tcm2_clock_ppm * 1e-6)
        n_tcm, next_tcm = 0, ph_tcm
        k = 0
        while k <= n_steps:
            cmd_slot = k % k_cmd == ph_cmd
            adc_slot, hb_slot = k % k_adc == 0, k % k_hb == ph_hb
            tcm_slot = k == next_tcm
            if tcm_slot:
                n_tcm += 1
                next_tcm = ph_tcm + round(n_tcm * tcm_period)
            truth_slot = k % k_truth == 0
            if cmd_slot or adc_slot or hb_slot or tcm_slot or truth_slot:
                t = k * dt
                t_abs = t0 + t
                x = veh.x
                if cmd_slot:
                    sp = self.scenario.setpoint(t)
                    demand = self.autopilot.demand_pct(x, sp, cmd_dt)
                    enabled = sp.enabled and inj.thrusters_enabled(t)
                    veh.command(demand, enabled)
                    send([encode_thrust(t_abs, thrust_seq, demand, enabled)], t)
                    thrust_seq = (thrust_seq + 1) % icd.SEQ_MODULO
                if adc_slot or hb_slot or tcm_slot:
                    veh.set_temperature(self.temperature(t))
                    nd = veh.nu_dot()
                if adc_slot or hb_slot:
                    silent, restart = inj.adc_state(t)
                    if restart:
                        seq, first = 0, True
                        send([encode_heartbeat(t_abs, icd.NMT_BOOT_UP)], t)
                    if adc_slot:
                        if silent:
                            inj.counts["adc"]["conversions_skipped_restart"] += 1
                        else:
                            mods = inj.adc_mods(t, seq)
                            conv = self.adc.sample(t_abs, seq, x, nd, first, mods)
                            send(encode_conversion(conv, latency, FRAME_SPACING_S), t, group=True,
                                 tags={"depth_spike_m": mods.depth_spike_m})
                            seq, first = (seq + 1) % icd.SEQ_MODULO, False
                    if hb_slot and not silent:
                        send([encode_heartbeat(t_abs, icd.NMT_OPERATIONAL)], t)
                if tcm_slot:
                    reading = self.tcm2.sample(t_abs, x, nd, inj.tcm2_mods(t))
                    text = inj.tcm2_line(t, tcm2_line(reading), reading.error_code)
                    if text is not None:
                        push(("tcm2", tcm2_end_of_line_s(reading, text), reading, text))
                if truth_slot:
                    row = [t_abs, *x[6:9].tolist(), *x[9:13].tolist(), *x[0:6].tolist()]
                    if self.keep_truth:
                        self.truth.append(row)
                    if self.on_truth:
                        self.on_truth(row)
                while heap and heap[0][0] <= t_abs:
                    yield heappop(heap)[2]
            if k == n_steps:
                break
            veh.step()
            k += 1
        while heap:
            yield heapq.heappop(heap)[2]

    def run(self) -> SimOutput:
        events = list(self.events())
        log = self.injector.sorted_log()
        return SimOutput(self.scenario.name, self.seed, self.duration_s, self.t0_s, events, self.truth,
                         [(e["t"], e["kind"], {"event": e["event"], **e["detail"]}) for e in log], log,
                         self.injector.counts, self.params)


def simulate(scenario: str, seed: int = 0, duration_s: float = 60.0, cfg: Config | None = None, **kw) -> SimOutput:
    """Run a scenario to the end and return everything (events, truth, faults, counts)."""
    return Simulation(scenario, seed, duration_s, cfg, **kw).run()


def stream(scenario: str, seed: int = 0, duration_s: float | None = None, cfg: Config | None = None,
           **kw) -> Iterator[tuple]:
    """Events in time order as they are simulated (duration None: endless; truth not kept)."""
    kw.setdefault("keep_truth", duration_s is not None)
    return Simulation(scenario, seed, duration_s, cfg, **kw).events()


def _ratio(rate_hz: float, sub_hz: float, what: str) -> int:
    k = rate_hz / sub_hz
    if abs(k - round(k)) > 1e-9 or round(k) < 1:
        raise ValueError(f"{what} {sub_hz} Hz must divide the truth rate {rate_hz} Hz")
    return int(round(k))
