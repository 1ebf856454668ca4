"""One closed-loop episode (:func:`run_episode`) and an episode with its oracle reference
(:func:`run_pair`): what every executor, in process or on Ray, runs.

Why an episode never raises on a SUMO fault: one broken simulation must not stop a suite; its
record says ``status: failed`` and why.
"""

from __future__ import annotations

import math
import time
from typing import Any

from bevcar.episodes.perception import make_corruption, make_perception
from bevcar.episodes.spec import EpisodeSpec, jsonable, oracle_spec, spec_identity
from sim.closedloop.env import HIGHWAY_PREFIX, SumoDriveEnv
from sim.closedloop.planner import PlannerConfig
from sim.closedloop.rollout import play

#: Key of an episode result that carries its snapshot arrays (never written to episodes.jsonl).
SNAPSHOTS_KEY = "_snapshots"


def run_episode(
    spec: EpisodeSpec,
    *,
    provider: Any = None,
    planner_config: PlannerConfig | None = None,
    oracle_progress_m: float | None = None,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """Run one closed-loop episode; returns its record (status ok or failed, never raises on SUMO faults)."""
    rec: dict[str, Any] = {
        "scenario": spec.scenario,
        "seed": int(spec.seed),
        "perception": spec.perception,
        "model": spec.model,
        "corruption": spec.corruption,
        "severity": int(spec.severity),
        "corruption_seed": int(spec.corruption_seed),
        "condition": spec.condition,
        "cell": spec.label,
        "horizon_s": spec.duration_s,
        "spec": spec_identity(spec),
        "backend": "highway-env" if spec.scenario.startswith(HIGHWAY_PREFIX) else "sumo",
        "status": "ok",
        "reason": "",
    }
    t_start = time.perf_counter()
    env = None
    result = None
    steps = 0
    try:
        perception = provider if provider is not None else make_perception(spec)
        env = SumoDriveEnv(
            spec.scenario,
            perception=perception,
            corruption=make_corruption(spec, perception),
            action="curvature",
            duration_s=spec.duration_s,
            perception_every=spec.perception_every,
            iou_every=spec.iou_every,
        )
        rec["model"] = env.provider.model
        result = play(env, int(spec.seed), planner_config=planner_config, oracle_progress_m=oracle_progress_m,
                      max_steps=max_steps, snapshots=spec.snapshots)  # fmt: skip
        steps = result.steps
        if result.fault:
            rec["status"], rec["reason"] = "failed", result.fault
        else:
            rec.update(result.metrics)
    except Exception as exc:  # noqa: BLE001 - a SUMO fault (or any episode error) must not stop the suite
        rec["status"], rec["reason"] = "failed", f"{type(exc).__name__}: {exc}"[:300]
    finally:
        if env is not None:
            try:
                env.close()
            except Exception as exc:  # noqa: BLE001 - a broken libsumo must not stop the suite
                if rec["status"] == "ok":
                    rec["status"], rec["reason"] = "failed", f"close: {type(exc).__name__}: {exc}"[:300]
    wall = time.perf_counter() - t_start
    rec["wall_s"] = wall
    rec["steps_per_s"] = steps / wall if wall > 0 else math.nan
    out = jsonable(rec)
    if result is not None and result.snapshots is not None and rec["status"] == "ok":
        out[SNAPSHOTS_KEY] = result.snapshots  # arrays: run_suite writes them apart from the record
    return out


#: Key of an episode result that carries its snapshot arrays (never written to episodes.jsonl).
SNAPSHOTS_KEY = "_snapshots"


def run_pair(spec: EpisodeSpec, oracle_progress_m: float | None = None) -> list[dict[str, Any]]:
    """The episode and, for non-oracle modes without a known reference, its oracle run first.

    ``oracle_progress_m``: the progress of the oracle episode of the same (scenario, seed) when
    it already ran (a sweep runs it once for all its cells).
    """
    out = []
    if spec.perception != "oracle" and oracle_progress_m is None:
        o = run_episode(oracle_spec(spec))
        out.append(o)
        if o["status"] == "ok":
            oracle_progress_m = o["progress_m"]
    out.append(run_episode(spec, oracle_progress_m=oracle_progress_m if spec.perception != "oracle" else None))
    return out
