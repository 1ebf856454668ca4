"""BEV pictures shared by the report's figures: a BEV as an image, and the vehicle error map.

Why numpy only: the demo episode strip draws BEVs without any model, so these stay apart from
:mod:`reports.qualitative`, which re-runs the network (torch).

Error map colours follow the paper's qualitative figure, for the vehicle channel inside the valid
mask: green where the model fixes the baseline's error, blue where the model adds an error the
baseline did not make, red where both err.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

GREEN = (0.10, 0.70, 0.20)
BLUE = (0.15, 0.35, 0.95)
RED = (0.90, 0.15, 0.10)


def error_map(
    pred: NDArray[np.bool_],
    base: NDArray[np.bool_],
    gt: NDArray[np.bool_],
    valid: NDArray[np.bool_],
) -> NDArray[np.float32]:
    """(Z, X, 3) RGB: green model fixes baseline, blue model adds error, red both wrong; grey GT."""
    err_m = (pred != gt) & valid
    err_b = (base != gt) & valid
    img = np.ones((*gt.shape, 3), np.float32)
    img[gt & valid] = (0.78, 0.78, 0.78)
    img[~valid] = (0.93, 0.93, 0.85)
    img[err_b & ~err_m] = GREEN
    img[err_m & ~err_b] = BLUE
    img[err_m & err_b] = RED
    return img


def bev_rgb(vehicle: NDArray[Any], drivable: NDArray[Any]) -> NDArray[np.float32]:
    """(Z, X, 3) picture of a BEV: drivable area grey, vehicles dark blue, rest white."""
    img = np.ones((*vehicle.shape, 3), np.float32)
    img[drivable > 0] = (0.75, 0.75, 0.75)
    img[vehicle > 0] = (0.05, 0.15, 0.55)
    return img
