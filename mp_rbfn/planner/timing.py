"""Where a planning step's time goes: per step, the phases of ``mp-rbfn demo`` and ``mp-rbfn drive``, and their
p50 / p99 over a run (``docs/commonroad.md``, "Where a step goes").

A step is one iteration of the control loop, from one state to the next (seconds, ``time.perf_counter``):

- ``service``: the candidate request's round trip as the client sees it (decoding included; a second request of
  the same step counts in), and ``server``, the server's own time inside it as its answers say (NaN: not said);
- ``collision``: checking the candidates against the other vehicles (their predicted poses included);
- ``checks_costs``: the planner's other checks (kinematics, road) and its costs, and the choice;
- ``bridge``: the CommonRoad worker (the goal test of the new state, over its pipe); 0 in the demo;
- ``rest``: everything else (the local reference and speed target, tracking and simulating the ego, the figures'
  sample, bookkeeping);
- ``planning`` = service + collision + checks_costs: the planning step (SPEC's ``step_latency_ms``);
- ``step``: the whole iteration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

PHASES = ("service", "server", "collision", "checks_costs", "bridge", "rest", "planning", "step")
STEP_TARGET_MS = 50.0  # issue 27: step p99 within half the period, on 2 cores with the server beside the planner


@dataclass
class StepTimes:
    """Per step [s]: ``add`` once per step, then ``phases()`` (arrays) and ``summary_ms()`` (p50 / p99 in ms)."""

    service: list[float] = field(default_factory=list)
    server: list[float] = field(default_factory=list)
    scoring: list[float] = field(default_factory=list)  # collision + checks_costs
    collision: list[float] = field(default_factory=list)
    bridge: list[float] = field(default_factory=list)
    step: list[float] = field(default_factory=list)

    def add(self, service: float, server: float, scoring: float, collision: float, bridge: float, step: float) -> None:
        for name, value in zip(
            ("service", "server", "scoring", "collision", "bridge", "step"),
            (service, server, scoring, collision, bridge, step),
            strict=True,
        ):
            getattr(self, name).append(float(value))

    def __len__(self) -> int:
        return len(self.step)

    def phases(self) -> dict[str, np.ndarray]:
        """Each phase of ``PHASES`` per step [s]."""
        service, scoring, collision, bridge, step = (
            np.asarray(getattr(self, name), dtype=np.float64)
            for name in ("service", "scoring", "collision", "bridge", "step")
        )
        planning = service + scoring
        return {
            "service": service,
            "server": np.asarray(self.server, dtype=np.float64),
            "collision": collision,
            "checks_costs": scoring - collision,
            "bridge": bridge,
            "rest": np.maximum(step - planning - bridge, 0.0),
            "planning": planning,
            "step": step,
        }

    def summary_ms(self) -> dict[str, dict[str, float | None]]:
        """{phase: {"p50": ms, "p99": ms}} (None where a phase was not measured, e.g. no server time)."""
        out: dict[str, dict[str, float | None]] = {}
        for name, seconds in self.phases().items():
            known = seconds[np.isfinite(seconds)]
            out[name] = {q: (float(np.percentile(known, p)) * 1e3 if len(known) else None)
                         for q, p in (("p50", 50), ("p99", 99))}  # fmt: skip
        return out


def phase_lines(summary: dict[str, dict[str, float | None]]) -> list[str]:
    """One line of p50 / p99 per phase, for the commands' summaries."""

    def ms(value: float | None) -> str:
        return "n/a" if value is None or not math.isfinite(value) else f"{value:.1f}"

    parts = [f"{name} {ms(q['p50'])} / {ms(q['p99'])}" for name, q in summary.items()]
    return ["step phases p50 / p99 [ms]: " + ", ".join(parts)]
