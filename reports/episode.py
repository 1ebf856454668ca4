"""A closed-loop episode of the reported suite run as pictures: a strip (PNG + PDF + SVG) and a GIF.

Why recorded, not re-simulated: the suite takes snapshots of the first episode of each cell
(:mod:`sim.closedloop.snapshots`), so the report shows an episode of the very run it reports,
with what perception saw beside what was true and the planner term that set the acceleration.
Which one: the most telling recorded episode (:func:`pick_episode`): a collision first, then
phantom braking, then missed obstacles, then any non-oracle episode, the oracle last.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from numpy.typing import NDArray
from PIL import Image

from reports.bev import bev_rgb
from reports.figures import save_figure
from sim.closedloop.snapshots import Snapshot, load_snapshots

#: Folder of a suite run that holds its snapshot files (bevcar.episodes.runner.SNAPSHOT_DIR; the
#: report does not import the suite's library).
SNAPSHOT_DIR = "episode_frames"
#: Columns of the strip (evenly spaced snapshots).
STRIP_COLUMNS = 6


@dataclass(frozen=True)
class RecordedEpisode:
    """A suite episode with its snapshots (``episode``: the record fields stored beside them)."""

    path: Path
    episode: dict[str, Any]
    snapshots: list[Snapshot]

    @property
    def title(self) -> str:
        e = self.episode
        outcome = "collision" if e.get("collision") else str(e.get("end_reason") or "?")
        ds = e.get("driving_score")
        return (
            f"{e.get('cell')}: {e.get('scenario')} seed {e.get('seed')} "
            f"({outcome}, DS {'n/a' if ds is None else f'{ds:.1f}'}, phantom braking events {e.get('phantom_events', 'n/a')})"
        )


def recorded_episodes(suite_dirs: Sequence[Path]) -> list[RecordedEpisode]:
    """Every episode with snapshots in the given suite folders (sorted by file name)."""
    out = []
    for d in suite_dirs:
        for path in sorted((Path(d) / SNAPSHOT_DIR).glob("*.npz")):
            episode, snaps = load_snapshots(path)
            if snaps:
                out.append(RecordedEpisode(path, episode, snaps))
    return out


def _interest(e: Mapping[str, Any]) -> tuple[int, ...]:
    """Sort key, most telling first."""
    return (
        -int(bool(e.get("collision"))),
        -int(e.get("phantom_events") or 0),
        -int(e.get("missed_events") or 0),
        int(e.get("perception") == "oracle"),
    )


def pick_episode(episodes: Sequence[RecordedEpisode]) -> RecordedEpisode | None:
    """The episode the report shows (see the module docstring); None when none was recorded."""
    ranked = sorted(episodes, key=lambda r: (_interest(r.episode), r.path.name))
    return ranked[0] if ranked else None


def _u8(img: NDArray[np.floating]) -> NDArray[np.uint8]:
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


def perceived_rgb(s: Snapshot) -> NDArray[np.uint8]:
    """The perceived BEV (probabilities above 0.5), forward up."""
    return _u8(bev_rgb(s.perceived[0] > 0.5, s.perceived[1] > 0.5)[::-1])


def truth_rgb(s: Snapshot) -> NDArray[np.uint8]:
    """The ground-truth BEV, forward up."""
    return _u8(bev_rgb(s.truth[0], s.truth[1])[::-1])


def step_text(s: Snapshot) -> str:
    """Time, speed, the planner's command and its reason, and the shadow planner's on the truth."""
    return (
        f"t {s.time_s:.1f} s, {s.speed_mps:.1f} m/s\n"
        f"a {s.accel_mps2:+.1f} ({s.reason})\n"
        f"on truth {s.oracle_accel_mps2:+.1f} ({s.oracle_reason})"
    )


def write_strip(rec: RecordedEpisode, path: Path, n: int = STRIP_COLUMNS) -> Path:
    """Rows: front camera (when perception rendered one), perceived BEV, true BEV; n evenly spaced
    snapshots as columns, each captioned with :func:`step_text`."""
    snaps = rec.snapshots
    idx = sorted({round(i) for i in np.linspace(0, len(snaps) - 1, min(n, len(snaps)))})
    rows = (["front camera (as perceived)"] if snaps[0].camera is not None else []) + ["perceived BEV", "true BEV"]
    fig, axes = plt.subplots(len(rows), len(idx), figsize=(2.5 * len(idx), 2.3 * len(rows) + 0.9), squeeze=False)
    for c, i in enumerate(idx):
        s = snaps[i]
        pics = ([s.camera] if s.camera is not None else []) + [perceived_rgb(s), truth_rgb(s)]
        for r, pic in enumerate(pics):
            ax = axes[r][c]
            ax.imshow(pic, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(rows[r], fontsize=8)
        axes[-1][c].set_xlabel(step_text(s), fontsize=7)
    fig.suptitle(rec.title, fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)


def _composite(s: Snapshot, height: int = 200) -> NDArray[np.uint8]:
    """Camera (if any), perceived and true BEV side by side at one height (nearest-neighbour)."""
    pics = ([Image.fromarray(s.camera)] if s.camera is not None else []) + [
        Image.fromarray(perceived_rgb(s)), Image.fromarray(truth_rgb(s))
    ]
    pics = [p.resize((max(1, round(p.width * height / p.height)), height), Image.NEAREST) for p in pics]
    out = Image.new("RGB", (sum(p.width for p in pics) + 4 * (len(pics) - 1), height), (255, 255, 255))
    x = 0
    for p in pics:
        out.paste(p, (x, 0))
        x += p.width + 4
    return np.asarray(out)


def write_gif(rec: RecordedEpisode, path: Path, fps: float = 2.0) -> Path:
    """Every snapshot of the episode, animated (camera | perceived | true), looping."""
    images = [Image.fromarray(_composite(s)).convert("P", palette=Image.ADAPTIVE, colors=128) for s in rec.snapshots]
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0, optimize=False)
    return path
