"""Frame assembly: a WorldState in, a contract :class:`~bevcontract.SensorFrame` out.

Why: the simulator backends only know world state; everything downstream (corruptions, the
network, reports) speaks SensorFrame. ``SensorRig`` owns the per-episode calibration (optionally
jittered from a seed) and the precomputed render caches, so per-frame work is only the pose-
dependent part.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from bevcontract import CONDITIONS, Condition, RadarPoints, SensorFrame, rig_radars
from sim.sensors.camera import (
    CameraModel,
    Appearance,
    CameraRenderer,
    Lighting,
    RigJitter,
    jitter_camera_models,
    random_appearance,
    rig_camera_models,
)
from sim.sensors.radar import RadarConfig, RadarSimulator
from sim.world.state import WorldState

#: Image sizes (height, width) by name: native nuScenes, the network's input, and a tiny test size.
IMAGE_SIZES: dict[str, tuple[int, int]] = {
    "native": (900, 1600),
    "network": (448, 896),
    "tiny": (112, 224),
}


@dataclass(frozen=True)
class SensorRigConfig:
    """How frames are rendered.

    Attributes:
        width, height: rendered image size in pixels (intrinsics are scaled to it).
        jitter: per-episode calibration jitter half-ranges, or None for the exact nuScenes rig.
        lighting: global illumination (domain randomisation hook).
        condition: scene condition written into the frame ("day", "rain", "night").
        radar: radar model parameters.
        render_radar: False skips the radar (empty RadarPoints), e.g. for camera-only work.
        randomise_appearance: draw a ground palette (road, marking, walkway, grass colours and
            grain) per episode from the episode seed, like the calibration jitter.
    """

    width: int = 896
    height: int = 448
    jitter: RigJitter | None = None
    lighting: Lighting = field(default_factory=Lighting)
    condition: Condition = "day"
    radar: RadarConfig = field(default_factory=RadarConfig)
    render_radar: bool = True
    randomise_appearance: bool = False

    @staticmethod
    def named(size: str, **kw: Any) -> SensorRigConfig:
        """A config by image-size name (``native``, ``network`` or ``tiny``)."""
        if size not in IMAGE_SIZES:
            raise ValueError(f"unknown image size {size!r}; use one of {sorted(IMAGE_SIZES)}")
        h, w = IMAGE_SIZES[size]
        return SensorRigConfig(width=w, height=h, **kw)


class SensorRig:
    """Six cameras and five radars of the nuScenes rig, rendering WorldStates into SensorFrames.

    The calibration is fixed per episode: :meth:`new_episode` redraws the jitter (if configured)
    from an explicit seed and rebuilds the camera caches.
    """

    def __init__(self, config: SensorRigConfig = SensorRigConfig(), episode_seed: int = 0) -> None:
        if config.condition not in CONDITIONS:
            raise ValueError(f"condition must be one of {CONDITIONS}, got {config.condition!r}")
        self.config = config
        self.ego_T_radar = rig_radars()
        self.radar = RadarSimulator(self.ego_T_radar, config.radar)
        self.episode_seed = episode_seed
        self.cameras = CameraRenderer(self._camera_models(episode_seed), config.lighting)
        self.appearance = self._appearance(episode_seed)

    def _appearance(self, seed: int) -> Appearance:
        """The episode's ground palette: drawn from ``seed`` when configured, else the default."""
        if not self.config.randomise_appearance:
            return Appearance()
        return random_appearance(np.random.default_rng([seed, 0xA11]))

    def _camera_models(self, seed: int) -> tuple[CameraModel, ...]:
        """The rig's cameras at the configured size, jittered from ``seed`` when configured."""
        models = rig_camera_models(self.config.width, self.config.height)
        if self.config.jitter is not None:
            models = jitter_camera_models(
                models, np.random.default_rng([seed, 0x5EED]), self.config.jitter
            )
        return models

    def new_episode(self, episode_seed: int) -> None:
        """Redraw the calibration jitter and the palette for a new episode (each when configured)."""
        self.episode_seed = episode_seed
        self.appearance = self._appearance(episode_seed)
        if self.config.jitter is not None:
            textures = self.cameras.textures  # the map texture does not depend on the calibration
            self.cameras = CameraRenderer(
                self._camera_models(episode_seed), self.config.lighting, textures
            )

    @property
    def pix_T_cam(self) -> np.ndarray:
        """(6, 3, 3) intrinsics at the rendered resolution, CAMERA_NAMES order."""
        return np.stack([m.pix_T_cam for m in self.cameras.models])

    @property
    def ego_T_cam(self) -> np.ndarray:
        """(6, 4, 4) camera-to-ego extrinsics, CAMERA_NAMES order."""
        return np.stack([m.ego_T_cam for m in self.cameras.models])

    def render(
        self,
        world: WorldState,
        frame_id: str,
        rng: np.random.Generator,
        lighting: Lighting | None = None,
        meta: dict[str, Any] | None = None,
        condition: Condition | None = None,
        appearance: Appearance | None = None,
    ) -> SensorFrame:
        """Render one keyframe. ``rng`` drives every random draw of this frame (radar noise, clutter,
        radar phases), so the same world and seed give an identical frame. ``lighting`` and
        ``condition`` override the config for this frame (domain randomisation); the renderer draws
        the condition (day, rain or night look); ``appearance`` sets the ground palette (None: keep
        the current one); ``meta`` is merged into the frame's metadata."""
        cond = condition or self.config.condition
        if cond not in CONDITIONS:
            raise ValueError(f"condition must be one of {CONDITIONS}, got {cond!r}")
        if not isinstance(rng, np.random.Generator):
            raise TypeError(
                f"rng must be a numpy Generator (np.random.default_rng(seed)), got {type(rng).__name__}"
            )
        light = lighting or self.config.lighting
        images = self.cameras.render(world, light, cond, appearance or self.appearance)
        radar = self.radar.simulate(world, rng) if self.config.render_radar else None
        frame_meta = {
            "source": "sim",
            "sim_time_s": float(world.time_s),
            "episode_seed": int(self.episode_seed),
            "jittered": self.config.jitter is not None,
            "n_vehicles": len(world.vehicles),
            "ego_speed_mps": float(world.ego.speed_mps),
            "lighting": asdict(light),
        }
        frame_meta.update(meta or {})
        return SensorFrame(
            images=images,
            pix_T_cam=self.pix_T_cam,
            ego_T_cam=self.ego_T_cam,
            radar=radar if radar is not None else RadarPoints.empty(),
            ego_T_radar=self.ego_T_radar.copy(),
            world_T_ego=np.asarray(world.ego.world_T_ego, dtype=np.float64).copy(),
            timestamp_us=round(world.time_s * 1e6),
            frame_id=frame_id,
            condition=cond,
            meta=frame_meta,
        )
