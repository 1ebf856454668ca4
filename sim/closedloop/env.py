"""Gymnasium environment ``bevcar/SumoDrive-v0``: drive the ego through a scenario in closed loop.

Registration happens (idempotently) when this module is imported; gymnasium has no entry-point
discovery, so use ``gym.make("sim.closedloop.env:bevcar/SumoDrive-v0", scenario="highway")`` (the module
prefix imports this module first, also inside AsyncVectorEnv / Ray workers).

Backends: SUMO scenarios (``scenario="highway"``, any name of ``scenarios.list_scenarios()`` or a
YAML path) and highway-env (``scenario="highway-env:highway"``, ``merge``, ``roundabout``,
``intersection``; see :mod:`sim.world.highway`). Both emit the same WorldState, so sensors,
perception and the planner are shared.

Spaces:

* action ``Box([-1, -1], [1, 1], float32)``: ``a[0] * 6`` m/s^2 longitudinal acceleration (clipped to
  [-6, 3]); ``a[1]`` = steering angle ``a[1] * 0.5`` rad (``action="steer"``, kinematic bicycle,
  wheelbase 2.588 m) or curvature ``a[1] * 0.5`` 1/m (``action="curvature"``).
  :meth:`SumoDriveEnv.action_from` converts physical commands.
* observation ``"bev"`` (default): the perception provider's BEV probabilities, Box(0, 1,
  (8, 200, 200), float32) in OUTPUT_CHANNELS order in the contract grid; ``"sensors"``: a Dict of
  ``images`` (6, H, W, 3) uint8, ``radar`` (3500, 19) float32 zero padded, ``radar_count`` (1,)
  int32 and ``ego_speed_mps`` (1,) float32. Every call returns new arrays.

Reward (per step, the named terms are in ``info["rewards"]``): ``progress`` =
``PROGRESS_REWARD_PER_M * progress_m`` along the route (0.1 / m), ``collision`` =
``COLLISION_REWARD`` (-10) on an ego collision, ``offroad`` = ``OFFROAD_REWARD`` (-5) on leaving
the road, ``red_light`` = ``RED_LIGHT_REWARD`` (-1) per red-light violation. Termination: success
(route end), collision, off-road. Truncation: timeout ``L / (0.4 v_limit) + 20 s`` (time
that the world requires the ego to wait, judged on ground truth, is not counted, as for blocked:
a red signal or a stop sign, a queue behind a real vehicle, real traffic at a give-way line) or
the scenario duration, blocked. The rules and their thresholds are :mod:`sim.closedloop.rules`.

Constructor options: ``perception`` ("oracle" | "surrogate" | a provider such as
``ModelProvider(bevcar.models.registry.load(spec))`` | a callable, with ``perception_kwargs``), ``corruption``
(a :class:`corruptions.stream.CorruptionStream` the job assembled: every rendered frame passes
through it before perception, and ``reset`` resets it), ``duration_s`` (cap the scenario
duration; None or seconds in (0, 86400]), ``perception_every`` (perceive every k-th step and hold, e.g. 5 = the 2 Hz keyframe
rate; with a temporal corruption the frames in between are still rendered and pushed into the
stream so its history is that of a 10 Hz camera), ``iou_every`` (score the IoU of every k-th
frame only; the GT visibility, which only the IoU's valid mask reads, is rasterised on those
steps alone, which makes long sweeps cheaper), ``image_size`` (sensor rendering size by name;
by default the provider's own input size, e.g. the network's ``config.image_hw``, else "tiny").
Cameras and radar are rendered only when the provider or the observation needs them; ``env.frame`` is the clean rendered frame, ``env.perceived_frame`` the one perception got
(and the ``"sensors"`` observation shows). ``info`` holds scenario, seed, time_s, speed_mps,
progress_m, route_length_m, lateral_offset_m, red_light_violations, collided (and end_reason
and rewards after a step). The privileged route input of the planner is
:meth:`SumoDriveEnv.route_view`; :meth:`SumoDriveEnv.step_record` packs one step for the
metrics recorder.

Arguments are checked where they are given, with a one-line UsageError naming the valid values:
the constructor's, ``reset``'s ``seed`` (an integer >= 0; SUMO takes at most 2**31 - 1) and
``options`` (only the key ``scenario``), and ``step``'s action. ``step()`` after the episode
terminated or was truncated raises :class:`EpisodeEndedError` (a gymnasium ``ResetNeeded``):
call ``reset()`` to start the next one.

libsumo runs one simulation per process, and :mod:`sim.world.sumo` owns that rule: resetting a
SUMO env while another env (or SumoWorld) of the process is live raises
``SumoAlreadyRunningError`` naming the fix; an env's own reset (again) restarts its world, and
``close()`` frees libsumo. Use AsyncVectorEnv or Ray (one process per env) for parallel runs.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from bevcontract import DEFAULT_GRID, OUTPUT_CHANNELS, RADAR_FIELDS, RADAR_MAX_POINTS, BEVTarget, SensorFrame
from bevcontract.errors import UsageError
from corruptions.stream import CorruptionStream
from scenarios import load_scenario
from scenarios.spec import MAX_DURATION_S, MAX_SEED
from sim.closedloop import rules
from sim.closedloop.perception import make_provider
from sim.closedloop.planner import PlanOutput, default_ego_T_ref
from sim.closedloop.recorder import StepRecord
from sim.sensors.gt import rasterize_target
from sim.sensors.rig import IMAGE_SIZES, SensorRig, SensorRigConfig
from sim.world.highway import HighwayWorld
from sim.world.route import RoutePath, RouteView
from sim.world.state import EGO_LENGTH_M, EGO_REAR_AXLE_TO_CENTRE_M, EGO_WHEELBASE_M, WorldState
from sim.world.sumo import SumoWorld

ENV_ID = "bevcar/SumoDrive-v0"
ACCEL_SCALE_MPS2 = 6.0
ACCEL_MAX_MPS2 = 3.0
STEER_SCALE_RAD = 0.5
CURVATURE_SCALE_1PM = 0.5
WHEELBASE_M = EGO_WHEELBASE_M
HIGHWAY_PREFIX = "highway-env:"
#: Reward terms (see the module docstring).
PROGRESS_REWARD_PER_M = 0.1
COLLISION_REWARD = -10.0
OFFROAD_REWARD = -5.0
RED_LIGHT_REWARD = -1.0
#: Timeout: the route at TIMEOUT_SPEED_FRACTION of its mean speed limit, plus TIMEOUT_SLACK_S.
TIMEOUT_SPEED_FRACTION = 0.4
TIMEOUT_SLACK_S = 20.0
#: How far ahead (m, along the path) the planner is told about stops and give-way junctions.
STOP_LOOKAHEAD_M = 60.0
#: Pedestrians on crossings reach the planner (privileged) within this distance (m) ahead of the
#: front bumper and within half a lane plus PEDESTRIAN_MARGIN_M (m) of the path.
PEDESTRIAN_LOOKAHEAD_M = 30.0
PEDESTRIAN_MARGIN_M = 1.5
YIELD_LOOKAHEAD_M = 50.0
#: The keys ``reset(options=...)`` takes.
RESET_OPTIONS: tuple[str, ...] = ("scenario",)


class EpisodeEndedError(UsageError, gym.error.ResetNeeded):
    """``step()`` after the episode terminated or was truncated: call ``reset()`` first."""



# --- the environment -----------------------------------------------------------------------------


def action_from(accel_mps2: float, curvature_1pm: float, action_mode: str) -> NDArray[np.float32]:
    """The normalised action for physical commands in an env of ``action_mode`` (``info["action_mode"]``):
    the inverse of the env's action mapping, usable without the env object (through wrappers)."""
    a0 = np.clip(accel_mps2 / ACCEL_SCALE_MPS2, -1, 1)
    if action_mode == "curvature":
        a1 = curvature_1pm / CURVATURE_SCALE_1PM
    else:
        a1 = math.atan(curvature_1pm * WHEELBASE_M) / STEER_SCALE_RAD
    return np.array([a0, np.clip(a1, -1, 1)], dtype=np.float32)


@dataclass(frozen=True)
class StepEvents:
    """The rules' verdicts on one step (see :mod:`sim.closedloop.rules`)."""

    progress_m: float
    red_lights: int
    collision: bool
    route_completed: bool
    offroad: bool
    blocked: bool


def _checked_duration(duration_s: Any) -> float | None:
    """The ``duration_s`` cap: None, or a finite number of seconds in (0, MAX_DURATION_S]."""
    if duration_s is None:
        return None
    ok = isinstance(duration_s, (int, float, np.integer, np.floating)) and not isinstance(duration_s, bool)
    if not ok or not (0.0 < float(duration_s) <= MAX_DURATION_S):  # NaN fails the comparison too
        raise UsageError(
            f"duration_s must be None (the scenario's own duration) or a number of seconds in "
            f"(0, {MAX_DURATION_S:g}], got {duration_s!r}"
        )
    return float(duration_s)


def _bev_rgb(probs: NDArray[np.floating]) -> NDArray[np.uint8]:
    """A small colour rendering of a BEV (rows flipped so forward is up)."""
    p = np.asarray(probs)
    img = np.full((p.shape[1], p.shape[2], 3), 30, dtype=np.float32)
    colours = {0: (90, 90, 90), 2: (200, 200, 60), 3: (60, 120, 60), 4: (220, 40, 40), 5: (240, 200, 0), 6: (220, 220, 220), 7: (40, 120, 250)}
    for ch, col in colours.items():
        a = np.clip(p[ch], 0, 1)[..., None]
        img = img * (1 - a) + np.array(col, np.float32) * a
    return np.ascontiguousarray(img[::-1]).astype(np.uint8)


class SumoDriveEnv(gym.Env):
    """Closed-loop driving in a SUMO (or highway-env) scenario; see the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenario: str = "highway",
        *,
        observation: str = "bev",
        action: str = "steer",
        perception: Any = "oracle",
        perception_kwargs: dict[str, Any] | None = None,
        image_size: str | None = None,
        gt_visibility: bool | None = None,
        duration_s: float | None = None,
        perception_every: int = 1,
        render_mode: str | None = None,
        corruption: CorruptionStream | None = None,
        iou_every: int = 1,
    ) -> None:
        super().__init__()
        if observation not in ("bev", "sensors"):
            raise UsageError(f"observation must be 'bev' or 'sensors', got {observation!r}")
        if action not in ("steer", "curvature"):
            raise UsageError(f"action must be 'steer' or 'curvature', got {action!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise UsageError(f"render_mode must be None or one of {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.scenario_name = str(scenario)
        self.observation_mode = observation
        self.action_mode = action
        self.provider = make_provider(perception, **(perception_kwargs or {}))
        if image_size is not None and image_size not in IMAGE_SIZES:
            raise UsageError(
                f"image_size {image_size!r} is unknown; use one of {sorted(IMAGE_SIZES)} "
                "or None (the perception's own size)"
            )
        #: rendered camera size (H, W)
        self.image_hw: tuple[int, int] = (
            IMAGE_SIZES[image_size] if image_size is not None else (self.provider.image_hw or IMAGE_SIZES["tiny"])
        )
        self.duration_s = _checked_duration(duration_s)
        if int(perception_every) < 1:
            raise UsageError(f"perception_every must be >= 1, got {perception_every!r}")
        self.perception_every = int(perception_every)
        if int(iou_every) < 1:
            raise UsageError(f"iou_every must be >= 1, got {iou_every!r}")
        self.iou_every = int(iou_every)
        self._needs_frame = self.provider.needs_sensors or observation == "sensors"
        if corruption is not None and not isinstance(corruption, CorruptionStream):
            raise UsageError(
                f"corruption must be a corruptions.stream.CorruptionStream or None, got {type(corruption).__name__}"
            )
        if corruption is not None and not self._needs_frame:
            raise UsageError(
                f"a corruption acts on rendered sensor frames, but perception {self.provider.name!r} with "
                f"observation {observation!r} renders none; use a sensor-based provider (the network) "
                "or observation='sensors' (the surrogate models conditions via condition=)"
            )
        self.corruption = corruption
        self.gt_visibility = (self.provider.name != "oracle") if gt_visibility is None else gt_visibility
        self.ego_T_ref = default_ego_T_ref()
        self.grid = DEFAULT_GRID
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._rig: Any = None
        if observation == "bev":
            self.observation_space = spaces.Box(0.0, 1.0, (len(OUTPUT_CHANNELS), self.grid.Z, self.grid.X), np.float32)
        else:
            h, w = self.image_hw
            self.observation_space = spaces.Dict(
                {
                    "images": spaces.Box(0, 255, (6, h, w, 3), np.uint8),
                    "radar": spaces.Box(-1e6, 1e6, (RADAR_MAX_POINTS, len(RADAR_FIELDS)), np.float32),
                    "radar_count": spaces.Box(0, RADAR_MAX_POINTS, (1,), np.int32),
                    "ego_speed_mps": spaces.Box(0.0, 100.0, (1,), np.float32),
                }
            )
        self.world: Any = None
        self._world_key: str | None = None
        self.route: RoutePath | None = None
        self.state: WorldState | None = None
        self.target: BEVTarget | None = None
        self.probs: NDArray[np.float32] | None = None
        self.frame: SensorFrame | None = None
        self.perceived_frame: SensorFrame | None = None
        self.episode_seed = 0
        self._ended, self._end_reason = False, ""

    # --- helpers ---------------------------------------------------------------------------

    def action_from(self, accel_mps2: float, curvature_1pm: float) -> NDArray[np.float32]:
        """The normalised action for physical commands (inverse of the action mapping)."""
        return action_from(accel_mps2, curvature_1pm, self.action_mode)

    def _commands(self, action: NDArray[np.floating]) -> tuple[float, float]:
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        accel = float(min(a[0] * ACCEL_SCALE_MPS2, ACCEL_MAX_MPS2))
        if self.action_mode == "curvature":
            kappa = float(a[1] * CURVATURE_SCALE_1PM)
        else:
            kappa = float(math.tan(a[1] * STEER_SCALE_RAD) / WHEELBASE_M)
        return accel, kappa

    def _make_world(self, name: str) -> Any:
        if name.startswith(HIGHWAY_PREFIX):
            return HighwayWorld(name[len(HIGHWAY_PREFIX) :], duration_s=self.duration_s)
        try:
            scn = load_scenario(name)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        if self.duration_s is not None:
            scn = scn.with_(duration_s=float(self.duration_s))
        return SumoWorld(scn)

    @property
    def scores_iou(self) -> bool:
        """Whether this step's frame enters the episode's IoU (every ``iou_every``-th step)."""
        return self._step_i % self.iou_every == 0

    @property
    def is_sumo(self) -> bool:
        return not self.scenario_name.startswith(HIGHWAY_PREFIX)

    def _signal_chars(self) -> dict[str, str]:
        if not self.is_sumo or self.route is None:
            return {}
        return self.world.traffic_light_states(j.tls_id for j in self.route.junctions if j.tls_id)

    def stop_required_at(self, s_ego_m: float) -> float | None:
        """Path distance to the next junction entry where the signal is red/yellow (or a stop sign)."""
        if self.route is None:
            return None
        chars = self._signal_chars_cache
        for j in self.route.junctions:
            d = j.s_m - s_ego_m
            if d < -1.0:
                continue
            if d > STOP_LOOKAHEAD_M:
                break
            if j.stop_sign and j.s_m not in self._stopped_at:
                return d
            if rules.signal_char(j, chars) in rules.STOP_SIGNALS:
                return d
            if d > 0:
                break
        return None

    def yield_required_at(self, s_ego_m: float) -> tuple[float, NDArray[np.float64]] | None:
        """(path distance, world conflict point) of the next junction where the ego gives way."""
        if self.route is None:
            return None
        front = EGO_REAR_AXLE_TO_CENTRE_M + EGO_LENGTH_M / 2.0
        for j in self.route.junctions:
            d = j.s_m - s_ego_m
            if d < front - 0.5:
                continue
            if d > YIELD_LOOKAHEAD_M:
                break
            minor = j.minor
            if j.tls_id:
                st = self._signal_chars_cache.get(j.tls_id, "")
                minor = 0 <= j.link_index < len(st) and st[j.link_index] == "g"
            if minor:
                k = int(np.clip(np.searchsorted(self.route.s_m, j.s_m + 8.0), 0, len(self.route.s_m) - 1))
                return d, self.route.xy_m[k]
            break
        return None

    def route_view(self) -> RouteView:
        """The planner's route input at the current state."""
        assert self.state is not None and self.route is not None
        view = self.route.view(self.state.ego.world_T_ego, self.s_ego_m, self.stop_required_at(self.s_ego_m))
        zones = tuple(
            (j.s_m - 2.0 - self.s_ego_m, j.s_m + j.length_m + 12.0 - self.s_ego_m)
            for j in self.route.junctions
            if -60.0 < j.s_m - self.s_ego_m < 60.0
        )
        if zones:
            view = replace(view, junction_zones_m=zones)
        ped = self._pedestrian_ahead_m(self.state)
        if ped is not None:
            view = replace(view, pedestrian_at_m=ped)
        y = self.yield_required_at(self.s_ego_m)
        if y is None:
            return view
        m = self.state.ego.world_T_ego
        cxy = (y[1] - m[:2, 3]) @ m[:2, :2]
        return replace(view, yield_at_m=float(y[0]), conflict_ego_xy_m=(float(cxy[0]), float(cxy[1])))

    def _rear_axle_xy(self, state: WorldState) -> NDArray[np.float64]:
        return state.ego.world_T_ego[:2, 3]

    def _render(self, state: WorldState) -> SensorFrame:
        """The clean sensor frame of this step (seeded by episode and step)."""
        if self._rig is None:
            h, w = self.image_hw
            self._rig = SensorRig(SensorRigConfig(width=w, height=h, condition=self.provider.condition))
        fid = f"closed:{self.scenario_name}:seed{self.episode_seed}:t{state.time_s:.2f}"
        # One scene per episode: per-scene corruption draws (a frozen camera) hold for the drive.
        scene = f"closed:{self.scenario_name}:seed{self.episode_seed}"
        rng = np.random.default_rng([self.episode_seed, self._step_i])
        return self._rig.render(state, fid, rng, meta={"scene": scene})

    def _observe(self, state: WorldState) -> None:
        """GT target every step; sensors, corruption and perception on perception steps."""
        # visibility (the IoU's valid mask) only on scored steps: nothing else reads it
        vis = self.gt_visibility and self.scores_iou
        self.target = rasterize_target(state, self.ego_T_ref, self.grid, with_visibility=vis)
        if self.probs is not None and self._step_i % self.perception_every != 0:
            # hold the last perception (e.g. 2 Hz keyframes: perception_every=5); a temporal
            # corruption still sees this step's frame as its history (a camera runs between keyframes)
            if self.corruption is not None and self.corruption.corruption.needs_history:
                self.corruption.push(self._render(state))
            return
        self.frame = self._render(state) if self._needs_frame else None
        self.perceived_frame = self.frame
        if self.corruption is not None and self.frame is not None:
            self.perceived_frame = self.corruption(self.frame)
        self.probs = self.provider.perceive(state, self.target, self.perceived_frame)

    def _obs(self) -> Any:
        if self.observation_mode == "bev":
            return np.array(self.probs, dtype=np.float32, copy=True)
        f = self.perceived_frame
        radar = np.zeros((RADAR_MAX_POINTS, len(RADAR_FIELDS)), np.float32)
        n = min(len(f.radar), RADAR_MAX_POINTS)
        radar[:n] = f.radar.points[:n]
        return {
            "images": np.array(f.images, dtype=np.uint8, copy=True),
            "radar": radar,
            "radar_count": np.array([n], dtype=np.int32),
            "ego_speed_mps": np.array([min(max(self.state.ego.speed_mps, 0.0), 100.0)], dtype=np.float32),
        }

    def _info(self, **extra: Any) -> dict[str, Any]:
        """What the agent and the scorer may read besides the observation (gymnasium's rule: a
        loop sees only ``obs`` and ``info``, so it runs unchanged through wrappers and vector
        envs; sim.closedloop.rollout is that loop). Planner inputs: ``route_view`` (privileged
        navigation), ``speed_mps``, ``dt_s``, ``action_mode``. Scorer inputs (privileged):
        ``gt_bev`` (the BEVTarget the shadow planner and the metrics read), ``world`` (the
        WorldState: other road users, collisions), ``route_s_m``, ``lane_width_m``,
        ``scores_iou``, ``perceived_frame`` (the sensors perception saw, None without sensors)
        and ``fault`` (a simulator fault of this step, '' when none)."""
        st = self.state
        info = {
            "scenario": self.scenario_name,
            "seed": int(self.episode_seed),
            "time_s": float(st.time_s),
            "speed_mps": float(st.ego.speed_mps),
            "progress_m": float(self.s_ego_m - self.s_start_m),
            "route_length_m": float(self.route_len_m),
            "lateral_offset_m": float(self.lat_m),
            "red_light_violations": int(self.red_violations),
            "collided": bool(self.collided),
            "dt_s": float(self.dt_s),
            "action_mode": self.action_mode,
            "perception": self.provider.name,
            "ego_T_ref": self.ego_T_ref.copy(),
            "route_view": self.route_view(),
            "route_s_m": float(self.s_ego_m),
            "lane_width_m": float(self.route.lane_width_m),
            "scores_iou": self.scores_iou,
            "gt_bev": self.target,
            "world": st,
            "perceived_frame": self.perceived_frame,
            "fault": self.world.fault_text() if self.is_sumo else "",
        }
        info.update(extra)
        return info

    # --- gym API ----------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Start an episode; ``options={"scenario": name}`` switches the scenario."""
        options = self._checked_options(options)
        name = str(options.get("scenario", self.scenario_name))
        if seed is not None:
            self._check_seed(seed, name)
        super().reset(seed=seed)
        # until this reset has finished, step() is refused (a failed reset leaves no episode)
        self._ended, self._end_reason = True, "the last reset() did not finish"
        world_seed = int(seed) if seed is not None else int(self.np_random.integers(2**31 - 1))
        if self.world is None or self._world_key != name:
            if self.world is not None:
                self.world.close()
            self.scenario_name = name
            self.world = self._make_world(name)
            self._world_key = name
        self.episode_seed = world_seed
        self._step_i = 0
        state = self.world.reset(seed=world_seed)
        self.state = state
        self.dt_s = float(self.world.scenario.step_length_s)
        self.route = self._build_route(state)
        self.route.reset_hint()
        self.s_ego_m, self.lat_m = self.route.project(self._rear_axle_xy(state))
        self.s_start_m = self.s_ego_m
        self.route_len_m = max(1.0, self.route.length_m - self.s_start_m)
        v_lim = float(np.mean(self.route.speed_mps))
        self.t_max_s = self.route_len_m / (TIMEOUT_SPEED_FRACTION * max(v_lim, 1.0)) + TIMEOUT_SLACK_S
        self.required_wait_s = 0.0  # time the world makes the ego wait: not counted by the timeout
        self.t0_s = float(state.time_s)
        self.collided = False
        self.red_violations = 0
        self._stopped_at: set[float] = set()
        self._blocked = rules.BlockedMonitor(self.t0_s, self.s_ego_m)
        self._signal_chars_cache = self._signal_chars()
        self.provider.reset(world_seed)
        if self.corruption is not None:
            self.corruption.reset()
        self.probs = None
        self.frame = self.perceived_frame = None
        self._observe(state)
        self._ended, self._end_reason = False, ""
        return self._obs(), self._info()

    def _checked_options(self, options: Any) -> dict[str, Any]:
        """``reset``'s options: a mapping of RESET_OPTIONS keys (refused before anything changes)."""
        if options is None:
            return {}
        if not isinstance(options, dict):
            raise UsageError(f"reset(options=...) must be a dict with keys {list(RESET_OPTIONS)}, got {type(options).__name__}")
        unknown = sorted(str(k) for k in options if k not in RESET_OPTIONS)
        if unknown:
            raise UsageError(f"reset(options=...) got unknown key(s) {unknown}; the valid keys are {list(RESET_OPTIONS)}")
        if "scenario" in options and not isinstance(options["scenario"], (str, os.PathLike)):
            raise UsageError(
                f"reset(options={{'scenario': ...}}) must be a scenario name or path (str), got {options['scenario']!r}"
            )
        return options

    @staticmethod
    def _check_seed(seed: Any, name: str) -> None:
        """A reset seed: a non-negative integer (gymnasium's rule), at most MAX_SEED for SUMO."""
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise UsageError(f"reset(seed=...) must be None or an integer >= 0, got {seed!r}")
        if not name.startswith(HIGHWAY_PREFIX) and seed > MAX_SEED:
            raise UsageError(f"reset(seed=...) must be <= {MAX_SEED} for a SUMO scenario (SUMO takes a 32-bit seed), got {seed!r}")

    def _build_route(self, state: WorldState) -> RoutePath:
        """The episode's reference path; each backend knows its own route (and where it ends)."""
        return self.world.route_path()

    def step(self, action: NDArray[np.floating]) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Apply the action for one step (0.1 s); see the module docstring for reward and ends."""
        action = self._checked_action(action)
        self._check_steppable()
        prev_s_m, signals_before = self.s_ego_m, self._signal_chars_cache
        state = self._simulate(action)
        events = self._apply_rules(state, prev_s_m, signals_before)
        terminated, reason = self._is_terminated(events)
        truncated, reason = self._is_truncated(state, events, terminated, reason)
        rewards = self._rewards(events, reason)
        self._observe(state)
        info = self._info(end_reason=reason, rewards=rewards)
        if terminated or truncated:
            self._ended, self._end_reason = True, f"the episode ended ({reason})"
        return self._obs(), float(sum(rewards.values())), terminated, truncated, info

    def _checked_action(self, action: Any) -> NDArray[np.float32]:
        """The action as a finite float32 (2,) array; anything else is refused before the world
        moves (a NaN would otherwise take the ego from motorway speed to 0 in one step)."""
        space = self.action_space
        try:
            a = np.asarray(action, dtype=np.float32)
        except (TypeError, ValueError):
            raise UsageError(f"action {action!r} is not numeric; the action space {space} takes two finite values") from None
        if a.shape != space.shape:
            raise UsageError(f"action has shape {a.shape}; the action space {space} takes shape {space.shape}")
        if not np.isfinite(a).all():
            raise UsageError(f"action {a.tolist()} is not finite; the action space {space} takes finite values (clipped to [-1, 1])")
        return a

    def _check_steppable(self) -> None:
        if self.world is None or self.state is None:
            raise RuntimeError("SumoDriveEnv.step() before reset()")
        if self._ended:
            raise EpisodeEndedError(f"SumoDriveEnv.step() without a running episode: {self._end_reason}; call reset() to start one")

    def _simulate(self, action: NDArray[np.floating]) -> WorldState:
        """Advance the world by one step under the action and locate the ego on its route."""
        accel, kappa = self._commands(action)
        state = self.world.step(accel_mps2=accel, curvature_1pm=kappa)
        self._step_i += 1
        self.state = state
        self._signal_chars_cache = self._signal_chars()
        if state.ego_active:
            self.s_ego_m, self.lat_m = self.route.project(self._rear_axle_xy(state))
        else:
            self.s_ego_m = max(self.s_ego_m, self.route.length_m)
        return state

    def _apply_rules(self, state: WorldState, prev_s_m: float, signals_before: dict[str, str]) -> StepEvents:
        """What the rules say about this step (and the episode's rule bookkeeping)."""
        front_m = EGO_REAR_AXLE_TO_CENTRE_M + state.ego.length_m / 2.0
        junctions = self.route.junctions
        red = rules.red_light_crossings(junctions, prev_s_m + front_m, self.s_ego_m + front_m, signals_before)
        self.red_violations += red
        self._stopped_at.update(rules.stop_sign_halts(junctions, self.s_ego_m + front_m, state.ego.speed_mps))
        collision = bool(state.collisions)
        self.collided = self.collided or collision
        waiting = self._wait_required(state, front_m)
        if waiting:
            self.required_wait_s += self.dt_s
        return StepEvents(
            progress_m=self.s_ego_m - prev_s_m,
            red_lights=red,
            collision=collision,
            route_completed=rules.route_completed(self.s_ego_m + front_m, self.route.length_m, state.ego_active),
            offroad=rules.is_offroad(self.lat_m, state.ego.width_m, self.route.lane_width_m, self.s_ego_m, junctions),
            blocked=self._blocked.update(float(state.time_s), self.s_ego_m, waiting),
        )

    def _pedestrian_ahead_m(self, state: WorldState) -> float | None:
        """Path distance (rear axle) of the nearest pedestrian on a crossing in the ego's path.

        "In the path": within half a lane plus PEDESTRIAN_MARGIN_M of the reference path, up to
        PEDESTRIAN_LOOKAHEAD_M ahead of the front bumper (a pedestrian about to step in front of
        the ego counts, one on the far half of the crossing does not).
        """
        peds = state.pedestrians_on_crossings
        if len(peds) == 0 or self.route is None:
            return None
        front_m = EGO_REAR_AXLE_TO_CENTRE_M + state.ego.length_m / 2.0
        lo, hi = self.s_ego_m + front_m - 1.0, self.s_ego_m + front_m + PEDESTRIAN_LOOKAHEAD_M
        ahead = np.nonzero((self.route.s_m >= lo) & (self.route.s_m <= hi))[0]
        if len(ahead) == 0:
            return None
        d2 = np.sum((peds[:, None, :] - self.route.xy_m[ahead][None, :, :]) ** 2, axis=2)  # (Q, K)
        j = np.argmin(d2, axis=1)
        reach = self.route.lane_width_m / 2.0 + PEDESTRIAN_MARGIN_M
        close = d2[np.arange(len(peds)), j] < reach**2
        if not close.any():
            return None
        return float(self.route.s_m[ahead[j[close]]].min() - self.s_ego_m)

    def _wait_required(self, state: WorldState, front_m: float) -> bool:
        """Whether the world makes the ego wait this step; the timeout and the blocked rule skip it.

        Why: a perfect driver waits at red signals and stop signs, in a queue behind real vehicles,
        at a give-way line while real traffic crosses and for pedestrians on a crossing. Judged on the simulator's ground truth
        (never on perception), so a perception-made stop (phantom braking, a frozen ego) still
        runs into the timeout.
        """
        if self.stop_required_at(self.s_ego_m) is not None:
            return True
        if state.ego.speed_mps >= rules.WAIT_SPEED_MPS:
            return False
        ped = self._pedestrian_ahead_m(state)
        if ped is not None and ped - front_m < rules.GIVE_WAY_RADIUS_M:
            return True
        if not state.vehicles:
            return False
        centres = np.array([v.centre_xy_m for v in state.vehicles])
        s_front = self.s_ego_m + front_m
        ahead = (self.route.s_m >= s_front) & (self.route.s_m <= s_front + rules.QUEUE_GAP_M)
        if rules.queued(self.route.xy_m[ahead], centres, self.route.lane_width_m / 2.0):
            return True
        y = self.yield_required_at(self.s_ego_m)
        if y is None or y[0] - front_m > rules.GIVE_WAY_RADIUS_M:
            return False
        speeds = np.array([math.hypot(*v.velocity_xy_mps) for v in state.vehicles])
        return rules.give_way_busy(np.asarray(y[1]), centres, speeds)

    def _is_terminated(self, events: StepEvents) -> tuple[bool, str]:
        """(terminated, reason): collision before success before off-road."""
        if events.collision:
            return True, "collision"
        if events.route_completed:
            return True, "success"
        if events.offroad:
            return True, "offroad"
        return False, ""

    def _is_truncated(self, state: WorldState, events: StepEvents, terminated: bool, reason: str) -> tuple[bool, str]:
        """(truncated, reason): blocked, then timeout, then the scenario's duration."""
        if terminated:
            return False, reason
        if events.blocked:
            return True, "blocked"
        if float(state.time_s) - self.t0_s - self.required_wait_s >= self.t_max_s:
            return True, "timeout"
        if self.world.done:
            return True, "duration"
        return False, reason

    def _rewards(self, events: StepEvents, reason: str) -> dict[str, float]:
        """The named reward terms of this step (their sum is the step's reward)."""
        return {
            "progress": PROGRESS_REWARD_PER_M * events.progress_m,
            "red_light": RED_LIGHT_REWARD * events.red_lights if events.red_lights else 0.0,
            "collision": COLLISION_REWARD if reason == "collision" else 0.0,
            "offroad": OFFROAD_REWARD if reason == "offroad" else 0.0,
        }

    def step_record(self, plan_sys: PlanOutput, plan_orc: PlanOutput, view: RouteView) -> StepRecord:
        """This step's evidence for :class:`sim.closedloop.recorder.EpisodeRecorder`."""
        assert self.state is not None and self.target is not None and self.probs is not None
        return StepRecord(
            world=self.state, target=self.target, probs=self.probs, plan_sys=plan_sys, plan_orc=plan_orc,
            s_m=self.s_ego_m, lat_m=self.lat_m, lane_width_m=self.route.lane_width_m,
            speed_limit_mps=view.speed_limit_mps, score_iou=self.scores_iou,
        )

    def render(self) -> NDArray[np.uint8] | None:
        """``rgb_array``: the current BEV (perceived) as a 200 x 200 colour image."""
        if self.render_mode != "rgb_array":
            return None
        if self.probs is None:
            return np.zeros((self.grid.Z, self.grid.X, 3), np.uint8)
        return _bev_rgb(self.probs)

    def close(self) -> None:
        """Release the simulation (safe to call repeatedly)."""
        if self.world is not None:
            self.world.close()
        self.world = None
        self._world_key = None


def register() -> None:
    """Register ``bevcar/SumoDrive-v0`` once (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="sim.closedloop.env:SumoDriveEnv")


register()
