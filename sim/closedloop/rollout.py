"""One closed-loop episode, played from what ``reset`` and ``step`` return: the only episode loop.

Why one loop that reads only ``obs`` and ``info``: gymnasium's rule that the agent sees the
observation and the info dict, nothing else of the env. The suite, the benchmarks, the tests and
the README example all play episodes through :func:`play`, so the same loop runs on the raw env,
through wrappers (``gym.make`` adds several) and on any env that fills the same info keys
(:meth:`sim.closedloop.env.SumoDriveEnv._info`).

Per step: the planner plans on the observation (the perceived BEV, observation mode ``bev``), the
shadow planner on the ground-truth BEV (``info["gt_bev"]``) for the metrics that compare them
(phantom braking, missed obstacles), the recorder logs both, the action goes back to ``step``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from bevcontract import OUTPUT_CHANNELS
from bevcontract.errors import UsageError
from sim.closedloop.env import action_from
from sim.closedloop.planner import Planner, PlannerConfig
from sim.closedloop.recorder import EpisodeRecorder, StepRecord
from sim.closedloop.snapshots import SnapshotTaker


@dataclass
class EpisodeResult:
    """What one played episode gives.

    Attributes:
        metrics: the recorder's episode metrics (docs/metrics.md); empty after a fault.
        fault: a simulator fault that ended the episode ('' when none), e.g. ``teleport: ego``.
        steps: env steps taken.
        snapshots: the snapshot arrays (sim.closedloop.snapshots) when asked for, else None.
    """

    metrics: dict[str, Any]
    fault: str
    steps: int
    snapshots: dict[str, Any] | None = None


def _checked_bev(obs: Any) -> np.ndarray:
    """The observation as the planner's BEV input, or one clear error (a sensors-mode env)."""
    if not isinstance(obs, np.ndarray) or obs.ndim != 3 or obs.shape[0] != len(OUTPUT_CHANNELS):
        raise UsageError(
            f"the closed loop plans on BEV observations (8, Z, X); this env observes {type(obs).__name__}"
            + (f" {obs.shape}" if isinstance(obs, np.ndarray) else "")
            + ": make it with observation='bev'"
        )
    return obs


def _step_record(info: dict[str, Any], bev: np.ndarray, plan: Any, plan_orc: Any) -> StepRecord:
    return StepRecord(
        world=info["world"], target=info["gt_bev"], probs=bev, plan_sys=plan, plan_orc=plan_orc,
        s_m=info["route_s_m"], lat_m=info["lateral_offset_m"], lane_width_m=info["lane_width_m"],
        speed_limit_mps=info["route_view"].speed_limit_mps, score_iou=info["scores_iou"],
    )  # fmt: skip


def play(
    env: Any,
    seed: int,
    *,
    planner_config: PlannerConfig | None = None,
    oracle_progress_m: float | None = None,
    max_steps: int | None = None,
    snapshots: bool = False,
    score: bool = True,
) -> EpisodeResult:
    """Reset ``env`` with ``seed`` and drive the episode to its end with the planner.

    ``oracle_progress_m``: the oracle episode's progress on the same (scenario, seed), the
    reference of the efficiency metric; ``max_steps``: stop after that many steps (end reason
    ``max_steps``); ``snapshots``: keep the report's snapshots; ``score=False``: planner only, no
    shadow planner and no recorder (``metrics`` then holds only ``end_reason``), for timing.
    """
    obs, info = env.reset(seed=int(seed))
    cfg = planner_config or PlannerConfig()
    dt = float(info["dt_s"])
    planner, shadow = Planner(cfg, info["ego_T_ref"]), Planner(cfg, info["ego_T_ref"])
    oracle_mode = info["perception"] == "oracle"
    recorder = EpisodeRecorder(info["route_length_m"], dt, perfect_perception=oracle_mode, ego_T_ref=info["ego_T_ref"]) if score else None
    taker = SnapshotTaker(dt) if snapshots else None
    t0 = float(info["time_s"])
    limit = max_steps if max_steps is not None else math.inf
    steps, end_reason = 0, "max_steps"
    while steps < limit:
        bev, rv, v = _checked_bev(obs), info["route_view"], float(info["speed_mps"])
        plan = planner.plan(bev, rv, v, dt)
        if recorder is not None:
            plan_orc = plan if oracle_mode else shadow.plan(info["gt_bev"].stack(), rv, v, dt)
            recorder.record(_step_record(info, bev, plan, plan_orc))
            if taker is not None:
                taker.step(float(info["time_s"]) - t0, v, plan, plan_orc, bev, info["gt_bev"], info["perceived_frame"])
        obs, _, terminated, truncated, info = env.step(action_from(plan.accel_mps2, plan.curvature_1pm, info["action_mode"]))
        steps += 1
        if info["fault"]:
            return EpisodeResult({}, str(info["fault"]), steps)
        if terminated or truncated:
            end_reason = str(info["end_reason"])
            world = info["world"]
            if world.collisions and recorder is not None:
                recorder.collisions.append((float(world.time_s), world.collisions[0]))
            break
    if recorder is None:
        return EpisodeResult({"end_reason": end_reason}, "", steps)
    metrics = recorder.finish(end_reason, int(info["red_light_violations"]), None if oracle_mode else oracle_progress_m)
    return EpisodeResult(metrics, "", steps, taker.arrays() if taker is not None else None)
