"""The closed loop on a gymnasium vector env: SUMO sub-envs in worker processes give the same
episode records as the one-env loop for the same seeds."""

from __future__ import annotations

import json

import gymnasium as gym
from gymnasium.utils.env_checker import check_env

from sim.closedloop.env import ENV_ID, SumoDriveEnv
from sim.closedloop.rollout import play, play_vector

KW = {"scenario": "stopped_vehicle", "perception": "surrogate", "duration_s": 6.0}


def _same(a: dict, b: dict) -> bool:
    return json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True, default=str)


def test_two_sumo_workers_play_three_seeds_as_one_env_does() -> None:
    """Three seeds on two async workers: one worker plays two episodes (a masked reset between
    them), the other replays unscored once its only episode ends; every record is byte-equal."""
    single = []
    for seed in (0, 1, 2):
        env = SumoDriveEnv(**KW)
        try:
            single.append(play(env, seed).metrics)
        finally:
            env.close()
    envs = gym.make_vec(
        f"sim.closedloop.env:{ENV_ID}", num_envs=2, vectorization_mode="async",
        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.DISABLED}, **KW,
    )  # fmt: skip
    try:
        vec = play_vector(envs, [0, 1, 2])
    finally:
        envs.close()
    assert [r.fault for r in vec] == ["", "", ""]
    assert all(_same(a, r.metrics) for a, r in zip(single, vec, strict=True))
    assert len({json.dumps(m, sort_keys=True, default=str) for m in single}) == 3  # the seeds differ


def test_a_sub_env_passes_check_env() -> None:
    env = SumoDriveEnv(**KW)
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()
