"""What a fuzz target reports (:class:`TargetReport`), the whole run's report, and the checks
the mesh targets share."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["BATCH_BOUND_S", "FuzzReport", "TargetReport", "check_states", "counted_inputs"]

#: A batch (one poll round) must complete within this many seconds.
BATCH_BOUND_S = 5.0


@dataclass
class TargetReport:
    """What one target received and how it fared."""

    target: str
    frames: int = 0
    datagrams: int = 0
    valid_sent: int = 0
    wall_s: float = 0.0
    rejects: dict[str, int] = field(default_factory=dict)
    counters: dict[str, int] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures

    @property
    def rate(self) -> float:
        return self.frames / self.wall_s if self.wall_s > 0 else 0.0

    def fail(self, text: str) -> None:
        if len(self.failures) < 50:
            self.failures.append(text)

    def as_dict(self) -> dict[str, Any]:
        return {"target": self.target, "frames": self.frames, "datagrams": self.datagrams,
                "valid_sent": self.valid_sent, "wall_s": self.wall_s, "frames_per_s": self.rate,
                "rejects": self.rejects, "counters": self.counters, "failures": self.failures,
                "notes": self.notes, "ok": self.ok}


@dataclass
class FuzzReport:
    seed: int
    targets: list[TargetReport]
    wall_s: float

    @property
    def ok(self) -> bool:
        return all(t.ok for t in self.targets)

    def as_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, "wall_s": self.wall_s, "ok": self.ok,
                "targets": [t.as_dict() for t in self.targets]}

    def format(self) -> str:
        lines = [f"fuzz, seed {self.seed}"]
        lines.append(f"  {'target':18s} {'frames':>9s} {'datagrams':>9s} {'valid':>8s} "
                     f"{'wall s':>7s} {'frames/s':>9s}  verdict")
        for t in self.targets:
            lines.append(f"  {t.target:18s} {t.frames:9d} {t.datagrams:9d} {t.valid_sent:8d} "
                         f"{t.wall_s:7.2f} {t.rate:9.0f}  {'ok' if t.ok else 'FAIL'}")
        for t in self.targets:
            rej = ", ".join(f"{k} {v}" for k, v in sorted(t.rejects.items()) if v)
            lines.append(f"  {t.target}: rejects: {rej or 'none'}")
            ctr = ", ".join(f"{k} {v}" for k, v in sorted(t.counters.items()) if v)
            if ctr:
                lines.append(f"  {t.target}: counters: {ctr}")
            for n in t.notes:
                lines.append(f"  {t.target}: {n}")
            for f in t.failures[:10]:
                lines.append(f"  {t.target}: FAILURE: {f}")
        lines.append(f"wall time {self.wall_s:.1f} s; verdict: "
                     f"{'PASS' if self.ok else 'FAIL'}")
        return "\n".join(lines)


def check_states(rep: TargetReport, delivered: Iterable[Any]) -> None:
    """Every state a bus delivered must be valid (finite, inside the ball |x| < pi)."""
    for msg in delivered:
        s = msg.x[0] ** 2 + msg.x[1] ** 2 + msg.x[2] ** 2
        if not (math.isfinite(s) and s < math.pi ** 2):
            rep.fail(f"poll delivered an invalid state {msg}")


def counted_inputs(before: Mapping[str, int], after: Mapping[str, int]) -> int:
    """Inputs a bus counted between two snapshots of its counters (every input lands in exactly
    one counter; ``resync`` counts an event on top of one, not an input)."""
    from bridge.mesh.base import RESYNC

    return sum(after.values()) - sum(before.values()) - (after.get(RESYNC, 0) - before.get(RESYNC, 0))
