"""Fault injection for the simulated Kambara: each fault is switchable, scheduled, logged with
its time, and counted exactly as it reaches the captures, so the drivers' and estimator's
counters can be compared with faults.json.

Kinds (``Fault.kind``), with their ``params`` and defaults:
- ``can_drop``         window; each CAN frame lost with probability ``p`` (0.05).
- ``can_reorder``      window; two adjacent frames of a conversion swap places on the bus with
                       probability ``p`` (0.2) per pair (the receive times stay in bus order).
- ``adc_restart``      at t: ADC1 goes silent for ``gap_s`` (0.3), then sends the boot-up
                       heartbeat (0x00), restarts seq at 0 and flags status bit2 once.
- ``ref_fault``        window; the ADC reference reads ``vref_v`` (2.40 V, outside 2.45-2.55),
                       every channel is off by nominal/actual, status bit1 on every frame.
- ``clipping``         window; a shock of ``accel_m_s2`` ([40, 0, 0], about 4 g) on the felt
                       specific force: the accelerometer clips (status bit0).
- ``serial_corrupt``   window; a TCM2 line has one byte of its body replaced (never by CR, LF,
                       '$' or '*', so the line stays one line and its checksum must fail) with
                       probability ``p_corrupt`` (0.2), or is cut short with ``p_truncate`` (0.1).
- ``tcm2_silent``      window; the module sends nothing.
- ``mag_disturbance``  window; an extra field ``field_ned_ut`` ([0, 15, 0] uT, {I}) and the
                       E001 magnetic distortion alarm.
- ``magnet``           window; a field fixed to the vehicle ``field_body_ut`` ([6, -4, 3] uT,
                       {B}): a magnet or a battery placed near the TCM2, a new hard iron the
                       module does not flag.
- ``depth_spike``      at t: the next DEPTH conversion reads ``magnitude_m`` (2.0) deeper.
- ``thrusters_disabled`` window; THRUST_CMD flags bit0 clear (the thrust is zero).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import can
import numpy as np

from gateway.contract import icd

KINDS = ("can_drop", "can_reorder", "adc_restart", "ref_fault", "clipping", "serial_corrupt",
         "tcm2_silent", "mag_disturbance", "magnet", "depth_spike", "thrusters_disabled")
DEFAULTS = {
    "can_drop": {"p": 0.05},
    "can_reorder": {"p": 0.2},
    "adc_restart": {"gap_s": 0.3},
    "ref_fault": {"vref_v": 2.40},
    "clipping": {"accel_m_s2": [40.0, 0.0, 0.0]},
    "serial_corrupt": {"p_corrupt": 0.2, "p_truncate": 0.1},
    "tcm2_silent": {},
    "mag_disturbance": {"field_ned_ut": [0.0, 15.0, 0.0]},
    "magnet": {"field_body_ut": [6.0, -4.0, 3.0]},
    "depth_spike": {"magnitude_m": 2.0},
    "thrusters_disabled": {},
}
# A spike this far from the truth (m) is one a 3-sigma gate on a 5 mm transducer must reject.
SPIKE_GATE_M = 0.5
_FORBIDDEN_BYTES = {0x0A, 0x0D, ord("$"), ord("*")}


@dataclass
class Fault:
    kind: str
    t_s: float                     # start, s from the start of the run
    duration_s: float = 0.0        # window length (the silent gap for adc_restart)
    params: dict = field(default_factory=dict)
    enabled: bool = True

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown fault kind {self.kind!r}; known: {', '.join(KINDS)}")
        unknown = set(self.params) - set(DEFAULTS[self.kind])
        if unknown:
            raise ValueError(f"fault {self.kind}: unknown parameter(s) {sorted(unknown)}")
        self.params = {**DEFAULTS[self.kind], **self.params}

    @property
    def t_end_s(self) -> float:
        return self.t_s + self.duration_s

    def active(self, t_s: float) -> bool:
        return self.enabled and self.t_s <= t_s < self.t_end_s


def _zero_counts() -> dict:
    return {
        "can": {"frames_generated": {}, "frames_delivered": {}, "frames_dropped": {}, "reorder_swaps": 0,
                "frames_reordered": 0},
        "adc": {"conversions_generated": 0, "conversions_fully_lost": 0, "conversions_partial": 0,
                "conversions_skipped_restart": 0, "restarts": 0, "bootup_heartbeats_delivered": 0,
                "ref_fault_conversions": 0, "ref_fault_frames_delivered": 0,
                "clipping_conversions": 0, "clipped_frames_delivered": {}, "first_flag_frames_delivered": 0,
                "depth_frames_delivered": 0},
        "depth": {"spikes_injected": 0, "spikes_delivered": 0, "spikes_gated_worthy": 0},
        "tcm2": {"readings": 0, "lines_delivered": 0, "lines_clean": 0, "lines_corrupted": 0,
                 "lines_truncated": 0, "readings_silenced": 0, "lines_e001": 0, "lines_e002": 0},
        "thrust": {"commands_delivered": 0, "commands_disabled_delivered": 0},
    }


_FRAME_NAMES = {icd.MP_GYRO: "MP_GYRO", icd.MP_ACCEL: "MP_ACCEL", icd.MP_AUX: "MP_AUX", icd.DEPTH: "DEPTH",
                icd.THRUST_CMD: "THRUST_CMD", icd.ADC1_HEARTBEAT: "ADC1_HEARTBEAT"}


def _frame_name(frame_id: int) -> str:
    return _FRAME_NAMES.get(frame_id) or f"0x{frame_id:03X}"


def _inc(d: dict, key: str, n: int = 1) -> None:
    d[key] = d.get(key, 0) + n


class FaultInjector:
    """Applies a fault plan during a run; ``log`` and ``counts`` describe what reached the files.

    Times given to the methods are seconds from the run start; the log is written in the
    captures' absolute time (``t0_s`` added).
    """

    def __init__(self, plan: list[Fault], rng: np.random.Generator, t0_s: float = 0.0):
        self.plan = [f for f in plan if f.enabled]
        self.rng = rng
        self.t0_s = t0_s
        self.counts = _zero_counts()
        self.log: list[dict] = []
        for f in self.plan:
            if f.kind in ("depth_spike",):
                continue  # logged when it is applied
            detail = dict(f.params, duration_s=f.duration_s) if f.duration_s > 0 else dict(f.params)
            self._log(f.t_s, f.kind, "start" if f.duration_s > 0 else "at", detail)
            if f.duration_s > 0 and f.kind != "adc_restart":
                self._log(f.t_end_s, f.kind, "end", {})
        self._by_kind = {k: sorted((f for f in self.plan if f.kind == k), key=lambda f: f.t_s) for k in KINDS}
        self._pending_spikes = [f for f in self._by_kind["depth_spike"]]
        self._restart_done: set[int] = set()

    # ------------------------------------------------------------------ helpers

    def _log(self, t_s: float, kind: str, event: str, detail: dict) -> None:
        def clean(v):
            if isinstance(v, np.ndarray):
                v = v.tolist()
            if isinstance(v, float):
                return round(v, 9)
            if isinstance(v, (list, tuple)):
                return [clean(e) for e in v]
            return v
        self.log.append({"t": round(self.t0_s + t_s, 6), "kind": kind, "event": event,
                         "detail": {k: clean(v) for k, v in detail.items()}})

    def active(self, kind: str, t_s: float) -> Fault | None:
        for f in self._by_kind[kind]:
            if f.active(t_s):
                return f
        return None

    def sorted_log(self) -> list[dict]:
        return sorted(self.log, key=lambda e: (e["t"], e["kind"], e["event"]))

    # ------------------------------------------------------------------ ADC1 node

    def adc_state(self, t_s: float) -> tuple[bool, bool]:
        """(silent, restart_now): the node is silent during a restart gap; restart_now is True
        exactly once, at the first slot after the gap (boot-up, seq 0, status bit2)."""
        for i, f in enumerate(self._by_kind["adc_restart"]):
            if not f.enabled:
                continue
            if f.t_s <= t_s < f.t_s + f.params["gap_s"]:
                return True, False
            if t_s >= f.t_s + f.params["gap_s"] and i not in self._restart_done:
                self._restart_done.add(i)
                self.counts["adc"]["restarts"] += 1
                self._log(t_s, "adc_restart", "boot", {"gap_s": f.params["gap_s"]})
                return False, True
        return False, False

    def adc_mods(self, t_s: float, seq: int):
        from tools.sim.sensors import AdcMods
        mods = AdcMods()
        f = self.active("ref_fault", t_s)
        if f:
            mods.ref_fault_vref_v = float(f.params["vref_v"])
            self.counts["adc"]["ref_fault_conversions"] += 1
        f = self.active("clipping", t_s)
        if f:
            mods.accel_knock_m_s2 = np.asarray(f.params["accel_m_s2"], dtype=float)
            self.counts["adc"]["clipping_conversions"] += 1
        if seq % icd.DEPTH_EVERY_SEQ == 0 and self._pending_spikes and self._pending_spikes[0].t_s <= t_s:
            f = self._pending_spikes.pop(0)
            mods.depth_spike_m = float(f.params["magnitude_m"])
            self.counts["depth"]["spikes_injected"] += 1
            self._log(t_s, "depth_spike", "at", {"magnitude_m": mods.depth_spike_m, "seq": seq})
        return mods

    # ------------------------------------------------------------------ CAN bus

    def can_deliver(self, msgs: list[can.Message], t_s: float, group: bool = False,
                    tags: dict | None = None) -> list[can.Message]:
        """The frames that reach the gateway, in receive order (timestamps re-slotted).

        ``group``: the frames of one conversion (eligible for reordering and for the
        conversion-level loss counts). ``tags`` (id -> what the frame carries, e.g. "spike")
        lets delivered-content counts follow drops.
        """
        c = self.counts["can"]
        for m in msgs:
            _inc(c["frames_generated"], _frame_name(m.arbitration_id))
        drop = self.active("can_drop", t_s)
        kept = []
        for m in msgs:
            if drop and self.rng.random() < drop.params["p"]:
                _inc(c["frames_dropped"], _frame_name(m.arbitration_id))
            else:
                kept.append(m)
        if group:
            a = self.counts["adc"]
            a["conversions_generated"] += 1
            mp_ids = {icd.MP_GYRO, icd.MP_ACCEL, icd.MP_AUX}
            mp_kept = sum(1 for m in kept if m.arbitration_id in mp_ids)
            if mp_kept == 0:
                a["conversions_fully_lost"] += 1
            elif mp_kept < 3:
                a["conversions_partial"] += 1
            reorder = self.active("can_reorder", t_s)
            if reorder and len(kept) > 1:
                slots = [m.timestamp for m in kept]  # bus slots, in receive order
                i = 0
                while i < len(kept) - 1:
                    if self.rng.random() < reorder.params["p"]:
                        kept[i], kept[i + 1] = kept[i + 1], kept[i]
                        c["reorder_swaps"] += 1
                        c["frames_reordered"] += 2
                        i += 2
                    else:
                        i += 1
                for m, ts in zip(kept, slots):
                    m.timestamp = ts
        for m in kept:
            self._count_delivered(m, tags or {})
        return kept

    def _count_delivered(self, m: can.Message, tags: dict) -> None:
        name = _frame_name(m.arbitration_id)
        _inc(self.counts["can"]["frames_delivered"], name)
        a = self.counts["adc"]
        if m.arbitration_id in _ORDER:
            status = m.data[7]
            if status & icd.STATUS_CLIPPED:
                _inc(a["clipped_frames_delivered"], name)
            if status & icd.STATUS_REF_FAULT:
                a["ref_fault_frames_delivered"] += 1
            if status & icd.STATUS_FIRST:
                a["first_flag_frames_delivered"] += 1
            if m.arbitration_id == icd.DEPTH:
                a["depth_frames_delivered"] += 1
                spike = tags.get("depth_spike_m", 0.0)
                if spike:
                    self.counts["depth"]["spikes_delivered"] += 1
                    if abs(spike) >= SPIKE_GATE_M:
                        self.counts["depth"]["spikes_gated_worthy"] += 1
        elif m.arbitration_id == icd.ADC1_HEARTBEAT and m.data[0] == icd.NMT_BOOT_UP:
            a["bootup_heartbeats_delivered"] += 1
        elif m.arbitration_id == icd.THRUST_CMD:
            self.counts["thrust"]["commands_delivered"] += 1
            if not m.data[7] & icd.FLAG_ENABLED:
                self.counts["thrust"]["commands_disabled_delivered"] += 1

    def thrusters_enabled(self, t_s: float) -> bool:
        return self.active("thrusters_disabled", t_s) is None

    # ------------------------------------------------------------------ TCM2

    def tcm2_mods(self, t_s: float):
        from tools.sim.sensors import Tcm2Mods
        f = self.active("mag_disturbance", t_s)
        m = self.active("magnet", t_s)
        body = np.asarray(m.params["field_body_ut"], dtype=float) if m else None
        if f:
            return Tcm2Mods(np.asarray(f.params["field_ned_ut"], dtype=float), True, body)
        return Tcm2Mods(extra_field_body_ut=body)

    def tcm2_line(self, t_s: float, text: str, error_code: int) -> str | None:
        """The line as it reaches the serial port (None: the module is silent)."""
        t = self.counts["tcm2"]
        t["readings"] += 1
        if self.active("tcm2_silent", t_s):
            t["readings_silenced"] += 1
            return None
        f = self.active("serial_corrupt", t_s)
        kind = None
        if f:
            r = self.rng.random()
            if r < f.params["p_corrupt"]:
                kind = "corrupt"
            elif r < f.params["p_corrupt"] + f.params["p_truncate"]:
                kind = "truncate"
        if kind == "corrupt":
            star = text.index("*")
            i = int(self.rng.integers(1, star))
            choices = [b for b in range(256) if b not in _FORBIDDEN_BYTES and b != ord(text[i])]
            text = text[:i] + chr(choices[int(self.rng.integers(len(choices)))]) + text[i + 1:]
            t["lines_corrupted"] += 1
            self._log(t_s, "serial_corrupt", "corrupt", {"index": i})
        elif kind == "truncate":
            cut = int(self.rng.integers(1, len(text) - 1))
            text = text[:cut]
            t["lines_truncated"] += 1
            self._log(t_s, "serial_corrupt", "truncate", {"length": cut})
        else:
            t["lines_clean"] += 1
            if error_code & 0x001:
                t["lines_e001"] += 1
            if error_code & 0x002:
                t["lines_e002"] += 1
        t["lines_delivered"] += 1
        return text


_ORDER = {icd.MP_GYRO: 0, icd.MP_ACCEL: 1, icd.MP_AUX: 2, icd.DEPTH: 3}


def plan_from_json(items: list[dict]) -> list[Fault]:
    """Faults from JSON-like dicts {kind, t_s, duration_s?, params?, enabled?}."""
    return [Fault(d["kind"], float(d["t_s"]), float(d.get("duration_s", 0.0)), dict(d.get("params", {})),
                  bool(d.get("enabled", True))) for d in items]

