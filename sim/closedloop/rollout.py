"""One closed-loop episode, played from what ``reset`` and ``step`` return: the only episode loop.

Why one loop that reads only ``obs`` and ``info``: gymnasium's rule that the agent sees the
observation and the info dict, nothing else of the env. The suite, the benchmarks, the tests and
the README example all play episodes through :func:`play`, so the same loop runs on the raw env,
through wrappers (``gym.make`` adds several) and on any env that fills the same info keys
(:meth:`sim.closedloop.env.SumoDriveEnv._info`). :func:`play_vector` drives a gymnasium vector
env's sub-envs side by side with the same per-step logic (``_Driver``), one episode per seed.

Per step: the planner plans on the observation (the perceived BEV, observation mode ``bev``), the
shadow planner on the ground-truth BEV (``info["gt_bev"]``) for the metrics that compare them
(phantom braking, missed obstacles), the recorder logs both, the action goes back to ``step``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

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


class _Driver:
    """The planner, the shadow planner, the recorder and the snapshot taker of one episode, fed
    one (obs, info) at a time: what :func:`play` does per step, for one env or for each
    sub-env of a vector env (:func:`play_vector`)."""

    def __init__(self, info: dict[str, Any], cfg: PlannerConfig, *, snapshots: bool, score: bool) -> None:
        self.dt_s = float(info["dt_s"])
        self.planner, self.shadow = Planner(cfg, info["ego_T_ref"]), Planner(cfg, info["ego_T_ref"])
        self.oracle_mode = info["perception"] == "oracle"
        self.recorder = (
            EpisodeRecorder(info["route_length_m"], self.dt_s, perfect_perception=self.oracle_mode, ego_T_ref=info["ego_T_ref"])
            if score else None
        )  # fmt: skip
        self.taker = SnapshotTaker(self.dt_s) if snapshots and score else None
        self.t0_s = float(info["time_s"])
        self.steps = 0

    def act(self, obs: Any, info: dict[str, Any]) -> NDArray[np.float32]:
        """Plan on the observation (and the shadow on the truth), record, return the action."""
        bev, rv, v = _checked_bev(obs), info["route_view"], float(info["speed_mps"])
        plan = self.planner.plan(bev, rv, v, self.dt_s)
        if self.recorder is not None:
            plan_orc = plan if self.oracle_mode else self.shadow.plan(info["gt_bev"].stack(), rv, v, self.dt_s)
            self.recorder.record(_step_record(info, bev, plan, plan_orc))
            if self.taker is not None:
                self.taker.step(float(info["time_s"]) - self.t0_s, v, plan, plan_orc, bev, info["gt_bev"], info["perceived_frame"])
        self.steps += 1
        return action_from(plan.accel_mps2, plan.curvature_1pm, info["action_mode"])

    def result(self, info: dict[str, Any], ended: bool, oracle_progress_m: float | None) -> EpisodeResult:
        """The episode's result after the step that returned ``info`` (``ended``: it terminated
        or truncated; else the step limit stopped it)."""
        if info["fault"]:
            return EpisodeResult({}, str(info["fault"]), self.steps)
        end_reason = str(info["end_reason"]) if ended else "max_steps"
        if self.recorder is None:
            return EpisodeResult({"end_reason": end_reason}, "", self.steps)
        world = info["world"]
        if ended and world.collisions:
            self.recorder.collisions.append((float(world.time_s), world.collisions[0]))
        progress = None if self.oracle_mode else oracle_progress_m
        metrics = self.recorder.finish(end_reason, int(info["red_light_violations"]), progress)
        return EpisodeResult(metrics, "", self.steps, self.taker.arrays() if self.taker is not None else None)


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
    driver = _Driver(info, planner_config or PlannerConfig(), snapshots=snapshots, score=score)
    limit = max_steps if max_steps is not None else math.inf
    ended = False
    while driver.steps < limit:
        obs, _, terminated, truncated, info = env.step(driver.act(obs, info))
        if info["fault"] or terminated or truncated:
            ended = bool(terminated or truncated)
            break
    return driver.result(info, ended, oracle_progress_m)


def _sub_infos(infos: dict[str, Any], n: int) -> list[dict[str, Any]]:
    """Each sub-env's info from a vector env's batched infos (gymnasium: ``key`` holds the
    values, ``_key`` the mask of the sub-envs that returned it)."""
    out: list[dict[str, Any]] = [{} for _ in range(n)]
    for k, v in infos.items():
        if k.startswith("_"):
            continue
        per_env = _sub_infos(v, n) if isinstance(v, dict) else v  # nested dicts are batched alike
        for i in np.flatnonzero(infos[f"_{k}"]):
            out[i][k] = per_env[i]
    return out


def play_vector(
    envs: Any,
    seeds: Sequence[int],
    *,
    planner_config: PlannerConfig | None = None,
    oracle_progress_m: Sequence[float | None] | None = None,
    max_steps: int | None = None,
) -> list[EpisodeResult]:
    """Play one episode per seed on a gymnasium vector env, its sub-envs side by side.

    ``envs`` must be made with ``autoreset_mode=AutoresetMode.DISABLED``, e.g.
    ``gym.make_vec(ENV_ID, num_envs=N, vectorization_mode="async", vector_kwargs={"autoreset_mode":
    gym.vector.AutoresetMode.DISABLED}, scenario=...)`` (libsumo runs one SUMO per process, so
    SUMO scenarios need ``async``). A sub-env whose episode ended is reset with the next seed;
    when none is left it replays the last seed unscored until the others end. Each episode is
    driven by the per-step logic of :func:`play`, so the results equal ``[play(env, s) for s in
    seeds]`` on one env. Results are in ``seeds`` order.
    """
    cfg = planner_config or PlannerConfig()
    n, seeds = int(envs.num_envs), [int(s) for s in seeds]
    if not seeds:
        return []
    progress = list(oracle_progress_m) if oracle_progress_m is not None else [None] * len(seeds)
    limit = max_steps if max_steps is not None else math.inf
    results: list[EpisodeResult | None] = [None] * len(seeds)
    slot = [i if i < len(seeds) else -1 for i in range(n)]  # sub-env -> its episode (-1: unscored)
    obs, batched = envs.reset(seed=[seeds[k] if k >= 0 else seeds[-1] for k in slot])
    info = _sub_infos(batched, n)
    drivers = [_Driver(info[i], cfg, snapshots=False, score=True) for i in range(n)]
    queued = min(n, len(seeds))
    while any(k >= 0 for k in slot):
        actions = np.stack([drivers[i].act(obs[i], info[i]) for i in range(n)])
        obs, _, terminated, truncated, batched = envs.step(actions)
        info = _sub_infos(batched, n)
        done = np.zeros(n, dtype=np.bool_)
        for i in range(n):
            ended = bool(terminated[i] or truncated[i])
            if not (info[i]["fault"] or ended or drivers[i].steps >= limit):
                continue
            done[i] = True
            if slot[i] >= 0:
                results[slot[i]] = drivers[i].result(info[i], ended, progress[slot[i]])
            slot[i], queued = (queued, queued + 1) if queued < len(seeds) else (-1, queued)
        if done.any() and any(k >= 0 for k in slot):
            next_seeds = [seeds[k] if k >= 0 else seeds[-1] for k in slot]
            obs, batched = envs.reset(seed=next_seeds, options={"reset_mask": done})
            fresh = _sub_infos(batched, n)
            for i in np.flatnonzero(done):
                info[i] = fresh[i]
                drivers[i] = _Driver(fresh[i], cfg, snapshots=False, score=True)
    return [r for r in results if r is not None]
