"""The gymnasium environment: API compliance, registration, libsumo ownership, vectorisation, backends."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.utils.passive_env_checker import env_render_passive_checker

import sim.closedloop.env
from bevcontract import OUTPUT_CHANNELS
from sim.closedloop.env import ENV_ID, SumoDriveEnv
from sim.closedloop.perception import PerceptionProvider


def test_check_env_passes_through_make() -> None:
    env = gym.make(f"sim.closedloop.env:{ENV_ID}", scenario="highway", duration_s=4.0)
    try:
        # The render check would reset a second SUMO env while this one is live (refused: one
        # simulation per process), so the render modes are checked on their own below.
        check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()
    for mode in SumoDriveEnv.metadata["render_modes"]:
        env = gym.make(f"sim.closedloop.env:{ENV_ID}", scenario="highway", duration_s=2.0, render_mode=mode)
        try:
            env.reset(seed=0)
            env_render_passive_checker(env.unwrapped)
        finally:
            env.close()


def test_registration_is_idempotent_and_module_prefixed() -> None:
    sim.closedloop.env.register()
    sim.closedloop.env.register()
    assert ENV_ID in gym.registry
    env = gym.make(f"sim.closedloop.env:{ENV_ID}", scenario="stopped_vehicle", duration_s=2.0)
    obs, info = env.reset(seed=3)
    assert obs.dtype == np.float32 and obs.shape == (8, 200, 200)
    assert env.observation_space.contains(obs)
    env.close()
    env.close()


def test_sim_imports_no_torch() -> None:
    code = (
        "import sys, sim.closedloop.env, bevcar.suite, sim.closedloop.perception, sim.closedloop.planner, sim.closedloop.surrogate, "
        "sim.closedloop.recorder, sim.world.highway; assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_one_live_sumo_env_per_process_reset_twice_and_close_frees() -> None:
    a = SumoDriveEnv("highway", duration_s=3.0)
    b = SumoDriveEnv("stopped_vehicle", duration_s=3.0)
    try:
        a.reset(seed=0)
        a.step(np.zeros(2, np.float32))
        a.reset(seed=1)  # reset after reset restarts the env's own world
        a.step(np.zeros(2, np.float32))
        with pytest.raises(RuntimeError, match=r"one simulation per process.*highway.*close\(\)"):
            b.reset(seed=0)  # a is still live: refused, the message names a and the fix
        a.step(np.zeros(2, np.float32))  # a is unaffected
        a.close()
        b.reset(seed=0)  # closing a freed libsumo
        b.step(np.zeros(2, np.float32))
    finally:
        a.close()
        b.close()


def test_options_and_bad_args() -> None:
    with pytest.raises(ValueError, match="observation"):
        SumoDriveEnv("highway", observation="pixels")
    with pytest.raises(ValueError, match="unknown perception"):
        SumoDriveEnv("highway", perception="lidar")
    env = SumoDriveEnv("highway", duration_s=3.0)
    try:
        env.reset(seed=0, options={"scenario": "stopped_vehicle"})
        assert env.scenario_name == "stopped_vehicle"
        o1, *_ = env.step(env.action_from(0.0, 0.0))
        o2, *_ = env.step(env.action_from(0.0, 0.0))
        assert not np.shares_memory(o1, o2)
    finally:
        env.close()


def test_async_vector_env_runs_sumo_in_separate_processes() -> None:
    fns = [lambda: gym.make(f"sim.closedloop.env:{ENV_ID}", scenario="highway", duration_s=3.0) for _ in range(2)]
    venv = gym.vector.AsyncVectorEnv(fns, context="spawn")
    try:
        obs, _ = venv.reset(seed=[0, 1])
        assert obs.shape == (2, 8, 200, 200) and obs.dtype == np.float32
        for _ in range(3):
            obs, rew, term, trunc, info = venv.step(np.zeros((2, 2), np.float32))
        assert np.all(rew >= 0.0)
    finally:
        venv.close()


def test_highway_env_backend_axes_and_loop() -> None:
    env = SumoDriveEnv("highway-env:highway", duration_s=3.0)
    try:
        obs, info = env.reset(seed=0)
        st = env.state
        # highway-env lanes with a higher index lie to the ego's right: y < 0 in the ego frame
        hv = env.world.env.vehicle
        for v, box in zip([v for v in env.world.env.road.vehicles if v is not hv], st.vehicles):
            rel = np.asarray(box.centre_xy_m) - st.ego.world_T_ego[:2, 3]
            y_left = float(rel @ st.ego.world_T_ego[:2, 1])
            if v.lane_index[2] > hv.lane_index[2] and abs(v.position[0] - hv.position[0]) < 40:
                assert y_left < 0.0
        assert obs[0].sum() > 0, "drivable area rasterised"
        for _ in range(5):
            obs, r, term, trunc, info = env.step(env.action_from(0.0, 0.0))
        assert info["progress_m"] > 5.0
        assert abs(info["lateral_offset_m"]) < 0.5
    finally:
        env.close()


@pytest.mark.parametrize("name", ["merge", "roundabout", "intersection"])
def test_highway_env_scenarios_reset_with_continuous_actions(name: str) -> None:
    env = SumoDriveEnv(f"highway-env:{name}", duration_s=2.0)
    try:
        obs, _ = env.reset(seed=0)
        obs, *_ = env.step(env.action_from(0.5, 0.0))
        assert obs.shape == (8, 200, 200)
    finally:
        env.close()


def test_highway_env_ego_brakes_to_a_standstill_and_never_reverses() -> None:
    """highway-env lets vehicles reverse (MIN_SPEED -40 m/s); the ego only drives forward."""
    env = SumoDriveEnv("highway-env:intersection", duration_s=5.0)
    try:
        env.reset(seed=0)
        speeds = []
        for _ in range(30):
            env.step(env.action_from(-6.0, 0.0))
            speeds.append(env.state.ego.speed_mps)
        assert min(speeds) >= 0.0 and speeds[-1] == 0.0
        s_stop = env.s_ego_m
        for _ in range(5):
            env.step(env.action_from(-6.0, 0.0))
        assert env.s_ego_m == pytest.approx(s_stop, abs=1e-6)  # stands still, no creeping back
    finally:
        env.close()


def test_sensor_observation_mode() -> None:
    env = SumoDriveEnv("stopped_vehicle", observation="sensors", duration_s=2.0)
    try:
        check_env(env, skip_render_check=True, skip_close_check=True)
        obs, _ = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        assert obs["images"].shape[0] == 6 and obs["images"].dtype == np.uint8
        assert obs["radar"].dtype == np.float32 and obs["radar_count"].dtype == np.int32
    finally:
        env.close()


class _SizedProvider(PerceptionProvider):
    """A sensor-based provider built for 64 x 128 cameras (a network config's ``image_hw``)."""

    name = "sized"
    needs_sensors = True
    image_hw = (64, 128)

    def perceive(self, world, target, frame):  # noqa: ANN001, ANN201
        assert frame is not None
        self.seen_hw = frame.image_hw
        return np.zeros((len(OUTPUT_CHANNELS), *target.vehicle.shape), np.float32)


def test_sensors_render_at_the_perception_input_size_unless_told() -> None:
    """A network is fed images rendered at its own input size, not resized from the 112 x 224
    default; an explicit image_size still wins."""
    for image_size, want in ((None, (64, 128)), ("tiny", (112, 224))):
        provider = _SizedProvider()
        env = SumoDriveEnv("stopped_vehicle", observation="sensors", perception=provider, image_size=image_size, duration_s=1.0)
        try:
            obs, _ = env.reset(seed=0)
            assert obs["images"].shape[1:3] == want
            assert env.observation_space["images"].shape[1:3] == want
            assert provider.seen_hw == want
        finally:
            env.close()


def test_reward_terms_are_named_and_sum_to_the_reward() -> None:
    env = SumoDriveEnv("highway-env:highway", duration_s=2.0)
    try:
        env.reset(seed=0)
        _, reward, *_, info = env.step(env.action_from(0.0, 0.0))
        assert set(info["rewards"]) == {"progress", "red_light", "collision", "offroad"}
        assert reward == pytest.approx(sum(info["rewards"].values()))
        assert info["rewards"]["progress"] > 0.0
    finally:
        env.close()


def test_network_perception_is_built_by_the_job() -> None:
    with pytest.raises(ValueError, match="ModelProvider"):
        SumoDriveEnv("highway-env:highway", perception="network")


def test_iou_every_scores_every_kth_frame_and_skips_visibility_in_between() -> None:
    """Played by the rollout through a wrapper that watches what the loop reads (obs and info)."""
    import gymnasium as gym

    from sim.closedloop.rollout import play

    class Watch(gym.Wrapper):
        def __init__(self, env):  # noqa: ANN001, ANN204
            super().__init__(env)
            self.scored: list[bool] = []

        def _saw(self, info):  # noqa: ANN001, ANN202
            self.scored.append(info["scores_iou"])
            if not info["scores_iou"]:  # no visibility raster: every cell valid, every vehicle level 4
                assert info["gt_bev"].valid.all()

        def reset(self, **kw):  # noqa: ANN003, ANN201
            obs, info = self.env.reset(**kw)
            self._saw(info)
            return obs, info

        def step(self, action):  # noqa: ANN001, ANN201
            out = self.env.step(action)
            self._saw(out[-1])
            return out

    env = Watch(SumoDriveEnv("stopped_vehicle", perception="surrogate", action="curvature", duration_s=2.0, iou_every=4))
    try:
        res = play(env, 1, max_steps=10)
    finally:
        env.close()
    out = res.metrics
    scored = env.scored[:10]  # the frames the loop scored: the reset's and those of the first 9 steps
    assert res.steps == 10 and out["end_reason"] == "max_steps"
    assert scored == [k % 4 == 0 for k in range(10)]
    assert out["iou_frames"] == 3 and out["iou_vehicle_u"] >= out["iou_vehicle_i"] >= 0
    with pytest.raises(Exception, match="iou_every"):
        SumoDriveEnv("stopped_vehicle", iou_every=0)
