"""``EQUIGQ_PRECISION``: which precision the inference worker scores in, decided once at start-up.

``fp32`` / ``bf16`` are served as asked. ``auto`` serves bf16 only when all of these hold, else fp32:

1. the CPU does bf16 in hardware (``model.precision.native_bf16``; emulated bf16 is slower);
2. on the worker thread, with the worker's thread count, scoring the probe batch in bf16 takes at
   most 1 / :data:`MIN_SPEEDUP` of fp32's time (median of at least :data:`REPEATS` alternating
   calls after a warm-up of each, ``model.precision.time_precisions``) -- a small model need not
   gain anything;
3. the bf16 scores of the probe batch stay within :data:`MAX_ABS_DELTA` of fp32's (quality and
   collision): a screen against a checkpoint that bf16 breaks outright;
4. the weights have a recorded offline comparison (``model/weights/precision_checks.json``,
   ``model.precision.recorded_check``) saying their validation metrics and cell GSR in bf16 are
   unchanged within noise (``"bf16": "ok"``). Without one, ``auto`` serves fp32 and says so: a
   start-up probe cannot tell whether bf16 keeps the grasps that succeed.

On an accelerator ``auto`` serves fp32 (the probe describes the CPU); ``bf16`` forces it there.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

__all__ = ["PrecisionDecision", "choose_precision", "decide", "MIN_SPEEDUP", "MAX_ABS_DELTA", "REPEATS"]

#: bf16 must be at least this much faster than fp32 on the probe batch for ``auto`` to take it
MIN_SPEEDUP = 1.2
#: ``auto`` refuses bf16 when |fp32 - bf16| of quality or collision exceeds this on the probe batch
MAX_ABS_DELTA = 0.05
#: timed calls per precision at least (after one warm-up each)
REPEATS = 3


@dataclass(frozen=True)
class PrecisionDecision:
    """What the worker serves and why; ``public()`` is what /ready and /info show."""

    setting: str  # auto | fp32 | bf16
    precision: str  # fp32 | bf16: what is served
    reason: str
    native_bf16: bool | None  # None: not probed (forced precision)
    probe: str  # how native support was found out
    fp32_ms: float | None = None  # median time of the probe batch, when measured
    bf16_ms: float | None = None
    speedup: float | None = None  # fp32_ms / bf16_ms
    probe_poses: int | None = None
    agreement_checked: bool = False  # max |fp32 - bf16| measured on the probe batch
    max_abs_dq: float | None = None
    max_abs_dc: float | None = None
    max_abs_dscore: float | None = None
    #: a recorded offline comparison of validation metrics and cell GSR exists for these weights
    validation_checked: bool = False
    min_speedup: float = MIN_SPEEDUP
    max_abs_delta: float = MAX_ABS_DELTA

    def public(self) -> dict[str, Any]:
        return asdict(self)

    def summary(self) -> str:
        parts = [f"precision {self.precision} (EQUIGQ_PRECISION={self.setting}): {self.reason}"]
        if self.fp32_ms is not None:
            parts.append(f"probe batch: fp32 {self.fp32_ms:.1f} ms, bf16 {self.bf16_ms:.1f} ms ({self.speedup:.2f}x)")
        if self.agreement_checked:
            parts.append(f"fp32 vs bf16 on the probe batch ({self.probe_poses} poses): max |dq| {self.max_abs_dq:.4f}, "
                         f"max |dc| {self.max_abs_dc:.4f}")
        else:
            parts.append("fp32 vs bf16 agreement not measured")
        if not self.validation_checked:
            parts.append("validation metrics / cell GSR in bf16 not checked")
        return "; ".join(parts)


def decide(speedup: float, moved: float) -> tuple[str, str]:
    """``auto``'s rule on a CPU with native bf16: (precision, reason) from bf16's measured speed-up
    over fp32 and the largest |fp32 - bf16| of quality or collision on the probe batch."""
    if not speedup >= MIN_SPEEDUP:  # NaN too
        return "fp32", f"bf16 ran at {speedup:.2f}x fp32's speed on the probe batch (needs >= {MIN_SPEEDUP:g}x)"
    if not moved <= MAX_ABS_DELTA:
        return "fp32", (f"bf16 {speedup:.2f}x faster, but its scores moved by up to {moved:.3f} on the probe batch "
                        f"(> {MAX_ABS_DELTA:g})")
    return "bf16", (f"native bf16, {speedup:.2f}x faster on the probe batch (>= {MIN_SPEEDUP:g}x), "
                    f"scores within {moved:.4f}")


def choose_precision(setting: str, ev: Any) -> tuple[Any, PrecisionDecision]:
    """(the evaluator to serve, the decision) for a freshly loaded fp32 ``ev``. Runs on the
    inference thread: the timings are those of the thread and thread count that will serve."""
    from model import precision as mp

    if setting not in ("auto", "fp32", "bf16"):
        raise ValueError(f"precision: expected 'auto', 'fp32' or 'bf16', got {setting!r}")
    if setting == "fp32":
        return mp.with_precision(ev, "fp32"), PrecisionDecision(
            "fp32", "fp32", "forced by the setting", None, "not probed (forced)")
    # one bf16 evaluator for the probes and for serving: its bf16 copy of the weights is made once
    bf = mp.with_precision(ev, "bf16")
    if setting == "bf16":
        ag = mp.bf16_agreement(bf)
        return bf, PrecisionDecision(
            "bf16", "bf16", "forced by the setting", None, "not probed (forced)", probe_poses=ag["poses"],
            agreement_checked=True, max_abs_dq=ag["max_abs_dq"], max_abs_dc=ag["max_abs_dc"],
            max_abs_dscore=ag["max_abs_dscore"])
    fp = mp.with_precision(ev, "fp32")
    if ev.device.type != "cpu":
        return fp, PrecisionDecision("auto", "fp32", f"device {ev.device}: the bf16 probe describes the CPU only; "
                                     "set EQUIGQ_PRECISION=bf16 to force it", None, "not probed (not a CPU)")
    native, how = mp.native_bf16()
    if not native:
        return fp, PrecisionDecision("auto", "fp32", "no native bf16 on this CPU", False, how)
    record = mp.recorded_check(ev.weights_id)
    if record is None or record.get("bf16") != "ok":
        why = ("no recorded bf16 check (validation + cell) for weights " + str(ev.weights_id) if record is None
               else f"the recorded bf16 check of weights {ev.weights_id} says {record.get('bf16')!r}")
        return fp, PrecisionDecision("auto", "fp32", f"{why} in {mp.CHECKS.name}; set EQUIGQ_PRECISION=bf16 to "
                                     "force it", True, how, validation_checked=record is not None)
    batch = mp.probe_batch(bf)
    tm = mp.time_precisions(bf, repeats=REPEATS, batch=batch)
    ag = mp.bf16_agreement(bf, batch=batch)
    speedup = tm["fp32_ms"] / tm["bf16_ms"] if tm["bf16_ms"] > 0 else float("inf")
    precision, reason = decide(speedup, max(ag["max_abs_dq"], ag["max_abs_dc"]))
    return (bf if precision == "bf16" else fp), PrecisionDecision(
        "auto", precision, reason, True, how, fp32_ms=tm["fp32_ms"], bf16_ms=tm["bf16_ms"], speedup=speedup,
        probe_poses=tm["poses"], agreement_checked=True, max_abs_dq=ag["max_abs_dq"], max_abs_dc=ag["max_abs_dc"],
        max_abs_dscore=ag["max_abs_dscore"], validation_checked=True)
