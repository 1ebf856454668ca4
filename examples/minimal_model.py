"""The 30-line example: a complete BEV model for the testbed (numpy only, no network).

It keeps the model protocol of ``bevcontract.model`` with nothing of the testbed but
``ModelNeeds``: ``vehicle`` is the moving radar returns (ground speed from ``vx_comp, vy_comp``)
splatted into the grid, ``drivable_area`` a 7 m wide strip along the reference camera's axis plus
every cell under a vehicle. A toy, to show the contract; docs/evaluate-your-model.md explains it.

    python -m bevcar.models check examples/minimal_model.py:build
    python -m bevcar.robustness --model examples/minimal_model.py:build --frames 4
"""

import numpy as np

from bevcontract.model import ModelNeeds

CELLS, CELL_M, HALF_M = 200, 0.5, 50.0  # the contract grid: 200 x 200 cells of 0.5 m over +-50 m
VX_COMP, VY_COMP = 8, 9  # columns of radar.points (bevcontract.RADAR_FIELDS order)


class RadarSplat:
    name = "radar-splat"
    channels = ("drivable_area", "vehicle")  # the order predict() returns them in
    needs = ModelNeeds(cameras=False, radar=True)

    def __init__(self, min_speed_mps=0.5, gain=1.0):  # --model-arg values arrive as strings
        self.min_speed_mps, self.gain = float(min_speed_mps), float(gain)

    def predict(self, frames):
        out = np.zeros((len(frames), 2, CELLS, CELLS), np.float32)  # (B, channels, rows, cols)
        x_m = (np.arange(CELLS) + 0.5) * CELL_M - HALF_M  # column centres, m right of the camera
        for i, f in enumerate(frames):
            ref_T_ego = np.linalg.inv(f.ego_T_ref())  # ego -> reference camera (x right, z forward)
            p = f.radar.points
            xyz = p[:, :3] @ ref_T_ego[:3, :3].T + ref_T_ego[:3, 3]
            rows = np.floor((xyz[:, 2] + HALF_M) / CELL_M).astype(int)  # row 0 is 49.75 m behind
            cols = np.floor((xyz[:, 0] + HALF_M) / CELL_M).astype(int)  # column 0 is 49.75 m left
            moving = np.hypot(p[:, VX_COMP], p[:, VY_COMP]) > self.min_speed_mps
            keep = moving & (rows >= 0) & (rows < CELLS) & (cols >= 0) & (cols < CELLS)
            hits = np.zeros((CELLS + 4, CELLS + 4), np.float32)
            np.add.at(hits, (rows[keep] + 2, cols[keep] + 2), 1.0)
            hits = sum(hits[r : r + CELLS, c : c + CELLS] for r in range(5) for c in range(5))
            out[i, 1] = 1.0 - np.exp(-self.gain * hits)
            out[i, 0] = np.maximum(0.8 * (np.abs(x_m) < 3.5)[None, :], out[i, 1])
        return out


def build(**kwargs):
    return RadarSplat(**kwargs)
