"""Depth transducer (DEPTH frame, ADC1 ch8 pressure, ch9 excitation): ratiometric gauge
pressure -> depth of the transducer below the surface zero. Pure: frames in, samples out.

    p = 5 bar * (V_p * 5.0 / (2 * V_exc) - 0.5) / 4.0        (ICD section 1, gateway.contract.icd)
    depth_m = p / (rho g) - zero - b_d                      (MODELS.md 3: depth after the surface zero)

Decided here (the ICD says only "the surface reading captured at start"):
- The surface zero is the mean of the first ``sensors.depth.surface_zero_samples`` usable
  readings (1 s at 20 Hz nominal), and again after :meth:`DepthDecoder.zero` (a command).
  Samples published while it is being taken carry ``valid=False`` (depth relative to the
  running mean). A mean deeper than ``surface_zero_max_m`` is refused (the gateway was
  started, or the command given, under water): the previous zero stays (0 at start), the
  refusal is counted and logged.
- Invalid (published, ``valid=False``): status bit1; the same conversion's MotionPak frames
  said reference fault; pressure or excitation at full scale or status bit0 (``clipped``);
  output beyond the transducer's 0.5-4.5 V span (+/- margin). Rejected (not published): an
  excitation at or below 0 V, where the formula has no value.
- Sample time: the conversion's (the MotionPak frames of the same seq, see drivers.motionpak)
  when they were seen, else the DEPTH frame's receive time - ``sensors.depth.latency_s``
  (DEPTH is the fourth frame of its conversion on the bus, ~0.75 ms after GYRO).
- A lost DEPTH frame (a seq % 5 == 0 conversion without one) is counted in ``depth_gaps``;
  the 255 -> 0 step is one conversion, as the ICD warns.
"""
from __future__ import annotations


from gateway.contract import icd
from drivers.base import Counters
from reference_decoders.motionpak import seq_advance
from gateway.contract.config import Config
from gateway.contract.schema import DepthSample


class DepthDecoder:
    def __init__(self, cfg: Config, counters: Counters, apply_calibration: bool = True):
        d = cfg.sensors.depth
        self.icd = cfg.icd
        self.rho = cfg.vehicle.water_density_kg_m3
        self.bias_m = cfg.calibration.depth_bias_m if apply_calibration else 0.0
        self.latency_s = d.latency_s
        self.n_zero = d.surface_zero_samples
        self.zero_max_m = d.surface_zero_max_m
        self.conv_period_s = 1.0 / cfg.sensors.motionpak.rate_hz  # seq counts conversions
        self.c = counters
        self.zero_m = 0.0
        self.zero_established = False
        self._zero_acc: list[float] = []
        self._last_seq: int | None = None
        self._last_t = 0.0

    def zero(self) -> None:
        """Take the surface zero again over the next samples (the operator's command)."""
        self._zero_acc = []
        self.zero_established = False
        self.c.inc("depth_zero_commands")

    def resync(self) -> None:
        """ADC1 restarted: seq starts again (the zero is the transducer's, it stays)."""
        self._last_seq = None

    def add(self, seq: int, pressure_counts: int, excitation_counts: int, status: int, t: float,
            conversion_valid: bool | None = None, conversion_t_s: float | None = None) -> DepthSample | None:
        if status & icd.STATUS_FIRST:
            self.resync()
        if not self._track(seq, t):
            return None
        exc_v = float(icd.counts_to_volts(excitation_counts, self.icd))
        p_v = float(icd.counts_to_volts(pressure_counts, self.icd))
        if not exc_v > 0.0:
            self.c.reject("bad_excitation", f"DEPTH seq {seq}: excitation {exc_v:.4f} V")
            return None
        clipped = bool(icd.at_full_scale([pressure_counts, excitation_counts]).any()
                       or status & icd.STATUS_CLIPPED)
        pressure_pa = float(icd.depth_gauge_pressure_pa(p_v, exc_v, self.icd))
        # The output as a nominal 5 V excitation would give it: must lie on the transducer's span.
        out_v = 4.0 * pressure_pa / self.icd.depth_full_scale_pa + icd.DEPTH_OUTPUT_MIN_V
        in_span = (icd.DEPTH_OUTPUT_MIN_V - icd.DEPTH_OUTPUT_MARGIN_V <= out_v
                   <= icd.DEPTH_OUTPUT_MAX_V + icd.DEPTH_OUTPUT_MARGIN_V)
        valid = not (status & icd.STATUS_REF_FAULT) and conversion_valid is not False and not clipped
        if not in_span:
            valid = False
            self.c.inc("depth_out_of_span")
        if clipped:
            self.c.inc("depth_clipped")
        raw_m = float(icd.pressure_to_depth_m(pressure_pa, self.rho))
        if not self.zero_established and valid:
            self._take_zero(raw_m)
        if not self.zero_established:
            valid = False
            zero = sum(self._zero_acc) / len(self._zero_acc) if self._zero_acc else self.zero_m
        else:
            zero = self.zero_m
        self.c.inc("depth_samples")
        if not valid:
            self.c.inc("depth_invalid")
        t_s = conversion_t_s if conversion_t_s is not None else t - self.latency_s
        return DepthSample(t_s=t_s, seq=seq, depth_m=raw_m - zero - self.bias_m,
                           pressure_pa=pressure_pa, excitation_v=exc_v, valid=valid, clipped=clipped)

    def _take_zero(self, raw_m: float) -> None:
        self._zero_acc.append(raw_m)
        if len(self._zero_acc) < self.n_zero:
            return
        mean = sum(self._zero_acc) / len(self._zero_acc)
        self._zero_acc = []
        self.zero_established = True
        if abs(mean) > self.zero_max_m:
            self.c.inc("depth_zero_refused")
            self.c.note("zero", f"surface zero refused: the reading is {mean:.3f} m deep "
                                f"(> {self.zero_max_m} m); keeping zero {self.zero_m:.3f} m")
            return
        self.zero_m = mean
        self.c.inc("depth_zero_taken")

    def _track(self, seq: int, t: float) -> bool:
        """Count lost DEPTH frames; False for a duplicate or out-of-order one."""
        if self._last_seq is None:
            self._last_seq, self._last_t = seq, t
            return True
        back = (self._last_seq - seq) % icd.SEQ_MODULO
        if back == 0 and abs(t - self._last_t) < 0.5 * icd.SEQ_MODULO * self.conv_period_s:
            self.c.reject("duplicate_frame", f"DEPTH seq {seq} twice")
            return False
        if 0 < back <= icd.DEPTH_EVERY_SEQ and t - self._last_t < icd.SEQ_MODULO * self.conv_period_s / 2:
            self.c.reject("late_frame", f"DEPTH seq {seq} after seq {self._last_seq}")
            return False
        adv = seq_advance(self._last_seq, self._last_t, seq, t, self.conv_period_s) or icd.SEQ_MODULO
        skipped = adv - 1
        wraps, rest = divmod(skipped, icd.SEQ_MODULO)
        lost = wraps * icd.DEPTH_SLOTS_PER_WRAP + sum(
            1 for k in range(1, rest + 1) if (self._last_seq + k) % icd.SEQ_MODULO % icd.DEPTH_EVERY_SEQ == 0)
        if lost:
            self.c.inc("depth_gaps", lost)
        if seq % icd.DEPTH_EVERY_SEQ:
            self.c.inc("depth_off_cadence")  # the ICD sends DEPTH only on seq % 5 == 0
        self._last_seq, self._last_t = seq, t
        return True
