"""Run a scenario closed loop against a running server and summarise it.

``run("overtake", "grpc", "127.0.0.1:50051", steps=110)`` -> ``DemoResult`` with the executed ego states,
the obstacles' states, the plan of every step (chosen trajectory, a sample of the candidate fan),
per-step latencies split into service time and scoring time, and the summary figures.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from mp_rbfn.kernel.contract import OUTPUT_NAME, QUERY_FIELDS
from mp_rbfn.kernel.vehicle import VehicleProfile
from mp_rbfn.planner.costs import REJECTIONS, RESIDUAL_LIMIT_RAD, CostWeights
from mp_rbfn.planner.geometry import Footprint, rectangle_distance
from mp_rbfn.planner.motion import motion_figures
from mp_rbfn.planner.planner import STEP_S, CandidateSource, Planner
from mp_rbfn.planner.scenarios import SCENARIOS, Scenario
from mp_rbfn.planner.timing import StepTimes, phase_lines
from mp_rbfn.service.registry import DEFAULT_MODEL_NAME

FAN_SAMPLE = 48  # candidates kept per step for the figures
STEP_BUDGET_MS = 100.0  # the replanning period: a whole planning step (request + scoring) must fit in it


@dataclass
class DemoResult:
    scenario: Scenario
    transport: str
    times: np.ndarray  # [K+1] s
    ego: np.ndarray  # [K+1, 5] executed states, STATE_ORDER [x, y, v, delta, theta]
    obstacles: np.ndarray  # [K+1, n_obs, 3] poses (x, y, theta)
    chosen: np.ndarray  # [K, 31, 5] the plan executed at each step (global frame)
    fans: np.ndarray  # [K, FAN_SAMPLE, 31, 2] a sample of each step's candidates (x, y); NaN-padded
    fan_feasible: np.ndarray  # [K, FAN_SAMPLE] bool
    n_candidates: np.ndarray  # [K]
    n_feasible: np.ndarray  # [K]
    rejections: dict[str, int]  # totals over all steps
    service_s: np.ndarray  # [K] request round trips
    scoring_s: np.ndarray  # [K] checks + costs + choice
    fallback_steps: int  # steps at which no new candidate passed every check ...
    fallback_kept_steps: int  # ... and of those, the ones at which the plan being executed went on
    clamped_steps: int
    kept_steps: int  # steps that went on with the plan being executed (no new candidate was better enough)
    dropped: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [K] candidates the server dropped
    step_times: StepTimes = field(default_factory=StepTimes)  # where each step's time went (planner.timing)
    initial_acceleration: bool = False  # the planner carried the car's acceleration as a0 (an a0-variant model)
    model: str = ""
    version: int = 0
    summary: dict[str, Any] = field(default_factory=dict)

    def summary_lines(self) -> list[str]:
        s = self.summary
        lines = [
            f"scenario {self.scenario.name} over {s['steps']} steps ({s['duration_s']:.1f} s), "
            f"model {self.model} v{self.version}, transport {self.transport}",
            f"maneuver completed: {'yes' if s['completed'] else 'NO'} ({s['reason']})",
            "min distance to the obstacle (footprint to footprint): "
            + ("n/a (no obstacle)" if s["min_distance_m"] is None else f"{s['min_distance_m']:.2f} m"),
            f"max lateral acceleration: {s['max_lat_acc_m_s2']:.2f} m/s^2",
            motion_line(s),
            f"candidates per step: median {s['candidates_median']:.0f}, feasible median {s['feasible_median']:.0f}; "
            f"new plan adopted at {s['steps'] - s['kept_steps']} of {s['steps']} steps",
            f"latency p50 / p99 [ms]: service {s['service_ms_p50']:.1f} / {s['service_ms_p99']:.1f}, "
            f"scoring {s['scoring_ms_p50']:.1f} / {s['scoring_ms_p99']:.1f}, "
            f"total {s['total_ms_p50']:.1f} / {s['total_ms_p99']:.1f}",
            f"planning step p99 {s['total_ms_p99']:.1f} ms of the {STEP_BUDGET_MS:.0f} ms replanning period: "
            + ("within" if s["total_ms_p99"] <= STEP_BUDGET_MS else "OVER")
            + f"; {s['dropped_median']:.0f} candidates a step (median) dropped by the server (feasible_only), "
            f"{s['wire_kb_median']:.0f} kB a step on the wire",
            f"steps without a feasible new candidate: {self.fallback_steps} of {s['steps']}",
            *phase_lines(s["phases_ms"]),
        ]
        if self.fallback_steps or self.clamped_steps:
            lines.append(
                f"  (the plan being executed went on at {self.fallback_kept_steps} of them); "
                f"clamped states: {self.clamped_steps}"
            )
        return lines


@contextlib.contextmanager
def open_source(transport: str, address: str) -> Iterator[CandidateSource]:
    """``grpc``: one long-lived PredictStream to HOST:PORT; ``rest``: a RestClient on the URL."""
    if transport == "grpc":
        from mp_rbfn.service.clients.grpc_client import GrpcClient

        with GrpcClient(address) as client, client.stream() as stream:
            yield stream
    elif transport == "rest":
        from mp_rbfn.service.clients.rest_client import RestClient

        with RestClient(address) as rest:
            yield rest
    else:
        raise ValueError(f"unknown transport {transport!r} (grpc or rest)")


@dataclass(frozen=True)
class ModelInterface:
    """What the planner needs to know of the model it calls: its vehicle (the planner's limits, costs and ego
    rectangle follow it) and whether its queries take a0 (the a0 variant: the planner carries the car's
    acceleration and asks for the accelerations output)."""

    vehicle: VehicleProfile
    query_fields: tuple[str, ...]
    outputs: tuple[str, ...]

    @property
    def initial_acceleration(self) -> bool:
        return "a0" in self.query_fields


def model_interface(transport: str, address: str, model: str | None) -> ModelInterface:
    """The interface of the model the planner will call (the server's default model when None), from the
    service's metadata (REST ``GET /v1/models/{name}``, gRPC ModelConfig parameters)."""
    name = model or DEFAULT_MODEL_NAME
    if transport == "grpc":  # one ModelConfig call: the vehicle, fields and outputs are all its parameters
        from mp_rbfn.service.clients.grpc_client import GrpcClient, vehicle_of_parameters

        with GrpcClient(address) as client:
            params = client.config_parameters(name)
        fields = tuple(params.get("query_fields", ",".join(QUERY_FIELDS)).split(","))
        outputs = tuple(params.get("outputs", OUTPUT_NAME).split(","))
        return ModelInterface(vehicle_of_parameters(params, name), fields, outputs)
    from mp_rbfn.service.clients.rest_client import RestClient, vehicle_of_description

    with RestClient(address) as rest:  # one GET /v1/models/{name}
        described = rest.describe(name)
    fields = tuple(described.get("query_fields", QUERY_FIELDS))
    outputs = tuple(described.get("outputs", (OUTPUT_NAME,)))
    return ModelInterface(vehicle_of_description(described, name), fields, outputs)


def for_vehicle(sc: Scenario, vehicle: VehicleProfile) -> Scenario:
    """``sc`` planned for ``vehicle``: its limits, and its rectangle as the ego's (rear axle at the wheelbase's
    middle, equal overhangs)."""
    ego = Footprint(vehicle.length_m, vehicle.width_m, vehicle.wheelbase_m / 2, sc.ego_footprint.n_discs)
    return replace(sc, vehicle=vehicle, ego_footprint=ego)


def run(
    scenario: str | Scenario,
    client_kind: str,
    target: str,
    steps: int,
    weights: CostWeights | None = None,
    seed: int = 0,
    commit_margin: float | None = 0.1,
    residual_limit_rad: float = RESIDUAL_LIMIT_RAD,
    commit_steps: int = 30,
    feasible_only: bool = True,
    version: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    model: str | None = None,
) -> DemoResult:
    """Drive ``scenario`` for ``steps`` planning steps of 0.1 s against the server at ``target``
    (``client_kind`` ``grpc``: HOST:PORT, ``rest``: a URL). ``commit_margin``, ``feasible_only``, ``version``,
    ``model``: see ``Planner`` (the scenario is planned for the model's vehicle profile, ``for_vehicle``);
    ``progress(step, steps)`` is called after every step."""
    sc = SCENARIOS[scenario]() if isinstance(scenario, str) else scenario
    interface = model_interface(client_kind, target, model)
    sc = for_vehicle(sc, interface.vehicle)
    rng = np.random.default_rng(seed)
    state = sc.start
    ego, chosen, fans, fan_ok = [state.as_array()], [], [], []
    n_cand, n_feas, service_s, scoring_s, dropped = [], [], [], [], []
    rejections = dict.fromkeys(REJECTIONS, 0)
    fallback = fallback_kept = clamped = kept = 0
    answered, served = "", 0
    step_times = StepTimes()
    with open_source(client_kind, target) as source:
        planner = Planner(
            sc, source, weights, commit_margin=commit_margin, commit_steps=commit_steps,
            residual_limit_rad=residual_limit_rad, feasible_only=feasible_only, version=version, model=model,
            initial_acceleration=interface.initial_acceleration,
        )  # fmt: skip
        for k in range(steps):
            started = time.perf_counter()
            step, state, was_clamped = planner.step(state, k * STEP_S)
            ego.append(state.as_array())
            chosen.append(step.executed)
            traj, feasible = step.candidates.trajectories, step.evaluation.feasible
            pick = _fan_sample(rng, feasible)
            fan = np.full((FAN_SAMPLE, traj.shape[1], 2), np.nan)
            fan[: len(pick)] = traj[pick, :, :2]
            ok = np.zeros(FAN_SAMPLE, dtype=bool)
            ok[: len(pick)] = feasible[pick]
            fans.append(fan)
            fan_ok.append(ok)
            n_cand.append(len(traj))
            n_feas.append(int(feasible.sum()))
            for name, count in step.evaluation.counts().items():
                rejections[name] += count
            dropped.append(sum((step.candidates.dropped or {}).values()))
            service_s.append(step.service_s)
            scoring_s.append(step.scoring_s)
            fallback += step.fallback
            fallback_kept += step.fallback and step.kept
            kept += step.kept
            clamped += was_clamped
            answered, served = step.candidates.model, step.candidates.version
            step_times.add(step.service_s, step.server_s, step.scoring_s, step.collision_s, 0.0,
                           time.perf_counter() - started)  # fmt: skip
            if progress is not None:
                progress(k + 1, steps)
    times = STEP_S * np.arange(steps + 1)
    obstacles = (
        np.stack([ob.predict(times) for ob in sc.obstacles], axis=1) if sc.obstacles else np.zeros((steps + 1, 0, 3))
    )
    result = DemoResult(
        scenario=sc, transport=client_kind, times=times, ego=np.array(ego), obstacles=obstacles,
        chosen=np.array(chosen), fans=np.array(fans), fan_feasible=np.array(fan_ok), n_candidates=np.array(n_cand),
        n_feasible=np.array(n_feas), rejections=rejections, service_s=np.array(service_s),
        scoring_s=np.array(scoring_s), fallback_steps=fallback, fallback_kept_steps=fallback_kept,
        clamped_steps=clamped, kept_steps=kept, dropped=np.array(dropped), model=answered, version=served,
        step_times=step_times, initial_acceleration=interface.initial_acceleration,
    )  # fmt: skip
    result.summary = summarise(result)
    return result


def motion_line(s: dict[str, Any]) -> str:
    """The driven longitudinal motion of a summary (``demo`` and ``drive``), one line."""

    def num(key: str, digits: int) -> str:
        return "n/a" if s.get(key) is None else f"{s[key]:.{digits}f}"

    carried = "a0 carried from plan to plan" if s.get("initial_acceleration") else "a(0) free (paper variant)"
    return (f"driven longitudinal jerk: max {num('max_jerk_m_s3', 1)} m/s^3, RMS {num('rms_jerk_m_s3', 2)} m/s^3, "
            f"largest step in a between 0.1 s steps {num('max_accel_step_m_s2', 2)} m/s^2 ({carried})")  # fmt: skip


def _fan_sample(rng: np.random.Generator, feasible: np.ndarray) -> np.ndarray:
    """Up to FAN_SAMPLE candidate indices for the figures: two thirds feasible ones (if there are), the rest
    rejected ones."""
    good, bad = np.nonzero(feasible)[0], np.nonzero(~feasible)[0]
    n_good = min(len(good), 2 * FAN_SAMPLE // 3)
    n_bad = min(len(bad), FAN_SAMPLE - n_good)
    return np.concatenate([rng.choice(good, n_good, replace=False), rng.choice(bad, n_bad, replace=False)])


def min_obstacle_distance(result: DemoResult) -> np.ndarray:
    """[K+1] exact footprint-to-footprint distance from the ego to the nearest obstacle (inf: none)."""
    sc, e = result.scenario, result.ego
    if not sc.obstacles:
        return np.full(len(e), np.inf)
    mine = sc.ego_footprint.corners(e[:, 0], e[:, 1], e[:, 4])
    dists = []
    for i, ob in enumerate(sc.obstacles):
        pose = result.obstacles[:, i]
        dists.append(rectangle_distance(mine, ob.footprint.corners(pose[:, 0], pose[:, 1], pose[:, 2])))
    out: np.ndarray = np.min(dists, axis=0)
    return out


def summarise(result: DemoResult) -> dict[str, Any]:
    dist = min_obstacle_distance(result)
    collided = bool(np.any(dist <= 0.0))
    done, reason = result.scenario.completed(result.ego, result.obstacles, collided)
    motion = motion_figures(result.ego[:, 2], result.ego[:, 3], STEP_S, result.scenario.vehicle.wheelbase_m)
    total = result.service_s + result.scoring_s

    def ms(x: np.ndarray, q: float) -> float:
        return float(np.percentile(x, q) * 1e3) if len(x) else float("nan")

    return {
        "scenario": result.scenario.name,
        "transport": result.transport,
        "steps": len(result.service_s),
        "duration_s": float(result.times[-1]),
        "completed": done,
        "reason": reason,
        "collision": collided,
        "min_distance_m": None if not result.scenario.obstacles else float(dist.min()),
        "max_lat_acc_m_s2": motion.max_lat_accel_m_s2,
        # the driven longitudinal motion (planner.motion): the steps in a where plans switch
        "max_accel_step_m_s2": motion.max_accel_step_m_s2,
        "max_jerk_m_s3": motion.max_jerk_m_s3,
        "rms_jerk_m_s3": motion.rms_jerk_m_s3,
        "initial_acceleration": result.initial_acceleration,
        "final_state": dict(zip(("x", "y", "v", "delta", "theta"), map(float, result.ego[-1]), strict=True)),
        "candidates_median": float(np.median(result.n_candidates)),
        "feasible_median": float(np.median(result.n_feasible)),
        "rejections": result.rejections,
        "fallback_steps": result.fallback_steps,
        "fallback_kept_steps": result.fallback_kept_steps,
        "clamped_steps": result.clamped_steps,
        "kept_steps": result.kept_steps,
        "service_ms_p50": ms(result.service_s, 50),
        "service_ms_p99": ms(result.service_s, 99),
        "scoring_ms_p50": ms(result.scoring_s, 50),
        "scoring_ms_p99": ms(result.scoring_s, 99),
        "total_ms_p50": ms(total, 50),
        "total_ms_p99": ms(total, 99),
        "step_budget_ms": STEP_BUDGET_MS,
        "within_budget": bool(ms(total, 99) <= STEP_BUDGET_MS),
        "phases_ms": result.step_times.summary_ms(),  # planner.timing: where the steps' time went
        "dropped_median": float(np.median(result.dropped)) if len(result.dropped) else 0.0,
        # queries, trajectories, in_domain, p_feasible and kinematic_violation of every candidate that travelled
        "wire_kb_median": float(np.median(result.n_candidates)) * (20 + 620 + 1 + 4 + 4) / 1e3,
    }
