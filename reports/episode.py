"""A closed-loop episode as pictures: a camera + BEV strip (PNG) and an animated GIF (Pillow).

Why a demo episode: the suite stores metrics, not frames. When a suite directory holds no frames,
a short episode is rendered here with the simulator (SUMO world, sensor rig, oracle BEV from
``sim.sensors.gt.rasterize_target``) so the report still shows what the car sees. Kept tiny (small images,
about 20 steps) because it runs on CPU inside the report build.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from numpy.typing import NDArray
from PIL import Image

from bevcar.contract import MAP_CLASSES, REF_CAMERA_INDEX
from reports.bev import bev_rgb
from scenarios import load_scenario
from sim.sensors.gt import rasterize_target
from sim.sensors.rig import SensorRig, SensorRigConfig
from sim.world.sumo import SumoWorld


@dataclass(frozen=True)
class EpisodeFrame:
    """One step: the front camera image (H, W, 3) uint8 and the BEV picture (Z, X, 3) uint8."""

    time_s: float
    camera: NDArray[np.uint8]
    bev: NDArray[np.uint8]


def render_demo_episode(
    scenario: str = "highway", seed: int = 0, steps: int = 20, image_hw: tuple[int, int] = (64, 128)
) -> list[EpisodeFrame]:
    """Drive ``steps`` steps of ``scenario`` with SUMO's own ego control; oracle BEV per step."""
    h, w = image_hw
    rig = SensorRig(SensorRigConfig(width=w, height=h, render_radar=False), episode_seed=seed)
    frames: list[EpisodeFrame] = []
    world = SumoWorld(load_scenario(scenario))
    try:
        state = world.reset(seed=seed)
        for step in range(steps):
            f = rig.render(
                state, f"demo:{scenario}:seed{seed}:step{step}", np.random.default_rng([seed, step])
            )
            target = rasterize_target(state, f.ego_T_cam[REF_CAMERA_INDEX], with_visibility=False)
            bev = bev_rgb(target.vehicle, target.map[MAP_CLASSES.index("drivable_area")])
            zc, xc = bev.shape[0] // 2, bev.shape[1] // 2
            bev[zc - 3 : zc + 3, xc - 2 : xc + 2] = (0.85, 0.1, 0.1)  # the reference camera (ego)
            frames.append(
                EpisodeFrame(
                    float(state.time_s),
                    np.asarray(f.images[REF_CAMERA_INDEX], np.uint8),
                    _u8(bev[::-1]),
                )
            )
            if world.done:
                break
            state = world.step()
    finally:
        world.close()
    return frames


def _u8(img: NDArray[np.floating]) -> NDArray[np.uint8]:
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def _composite(f: EpisodeFrame, height: int = 200) -> NDArray[np.uint8]:
    """Camera and BEV side by side at one height (nearest-neighbour scaling keeps it crisp)."""
    cam = Image.fromarray(f.camera)
    cam = cam.resize((max(1, round(cam.width * height / cam.height)), height), Image.NEAREST)
    bev = Image.fromarray(f.bev).resize((height, height), Image.NEAREST)
    out = Image.new("RGB", (cam.width + bev.width + 4, height), (255, 255, 255))
    out.paste(cam, (0, 0))
    out.paste(bev, (cam.width + 4, 0))
    return np.asarray(out)


def write_strip(frames: list[EpisodeFrame], path: Path, n: int = 5, title: str = "") -> Path:
    """A 2 x n strip (front camera over oracle BEV) at evenly spaced steps."""
    if not frames:
        raise ValueError("no episode frames to draw")
    idx = sorted({round(i) for i in np.linspace(0, len(frames) - 1, min(n, len(frames)))})
    fig, axes = plt.subplots(2, len(idx), figsize=(2.6 * len(idx), 4.2), squeeze=False)
    for c, i in enumerate(idx):
        axes[0][c].imshow(frames[i].camera)
        axes[0][c].set_title(f"t = {frames[i].time_s:.1f} s", fontsize=9)
        axes[1][c].imshow(frames[i].bev, interpolation="nearest")
        for ax in (axes[0][c], axes[1][c]):
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0][0].set_ylabel("front camera")
    axes[1][0].set_ylabel("BEV (forward up)")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, metadata={"Software": None})
    plt.close(fig)
    return path


def write_gif(frames: list[EpisodeFrame], path: Path, fps: float = 5.0) -> Path:
    """Animated GIF of camera + BEV per step, looping."""
    if not frames:
        raise ValueError("no episode frames to animate")
    images = [
        Image.fromarray(_composite(f)).convert("P", palette=Image.ADAPTIVE, colors=128)
        for f in frames
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(
        path,
        save_all=True,
        append_images=images[1:],
        duration=round(1000 / fps),
        loop=0,
        optimize=False,
    )
    return path
