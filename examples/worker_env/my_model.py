"""A model for worker mode: numpy only, no import of the testbed (it is not installed there).

It declares what the protocol asks for (``name``, ``channels``, ``needs``, ``predict``) with plain
Python values: ``needs`` is a dict with ModelNeeds' field names, since ``ModelNeeds`` itself lives in
the testbed. The "prediction" is a toy: the vehicle channel is the radar returns' density in the
BEV grid (a toy: its vehicle IoU is a fraction of a percent), so the example runs anywhere; put your network's forward pass in ``predict``.

    python -m bevcar.robustness --model examples/worker_env/my_model.py:build@ENV/bin/python --frames 4
"""

import sys

import numpy as np

#: The contract grid: 200 x 200 cells of 0.5 m in the reference-camera frame (x right, z forward).
CELLS, CELL_M, HALF_M = 200, 0.5, 50.0


class RadarDensity:
    name = "radar-density"
    channels = ("vehicle",)

    def __init__(self, blur: int = 1):
        self.blur = int(blur)
        self.needs = {"cameras": False, "radar": True, "image_hw": None, "history": 0, "device": "cpu"}

    def provenance(self):
        torch = sys.modules.get("torch")
        return {"kind": "toy radar density", "torch": getattr(torch, "__version__", None)}

    def predict(self, frames):
        out = np.zeros((len(frames), 1, CELLS, CELLS), np.float32)
        for i, f in enumerate(frames):
            ref_T_ego = np.linalg.inv(f.ego_T_ref())
            xyz = f.radar.points[:, :3].astype(np.float64) @ ref_T_ego[:3, :3].T + ref_T_ego[:3, 3]
            rows = np.floor((xyz[:, 2] + HALF_M) / CELL_M).astype(int)  # forward
            cols = np.floor((xyz[:, 0] + HALF_M) / CELL_M).astype(int)  # right
            keep = (rows >= 0) & (rows < CELLS) & (cols >= 0) & (cols < CELLS)
            grid = np.zeros((CELLS, CELLS), np.float32)
            np.add.at(grid, (rows[keep], cols[keep]), 1.0)
            for _ in range(self.blur):  # a 3 x 3 box blur, numpy only
                padded = np.pad(grid, 1)
                grid = sum(padded[r : r + CELLS, c : c + CELLS] for r in range(3) for c in range(3)) / 9.0
            out[i, 0] = 1.0 - np.exp(-8.0 * grid)
        return out


def build(blur: str = "1"):
    """Factory: keyword arguments arrive as strings (--model-arg blur=2)."""
    return RadarDensity(int(blur))
