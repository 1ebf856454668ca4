"""The checkpoints shipped in bevcar/weights: small, loadable, and they really segment.

Scores are measured on held-out simulator seeds (evaluation seeds, never used for training);
the floors sit well below the model card's figures so noise in a few frames cannot fail them,
while untrained weights (prior-initialised: no cell above threshold, IoU 0) fail every one.
"""

from __future__ import annotations

import numpy as np
import pytest

from bevcar.checkpoint import SHIPPED_WEIGHTS, load_model, shipped_weights
from bevcar.config import get_config
from bevcar.inference import predict
from bevcar.metrics import IoUAccumulator
from corruptions import get_corruption
from sim.frame_source import EVAL_SEED_OFFSET, SimStreamSpec, sim_frames

FLOORS = {  # preset -> (vehicle IoU by day, drivable-area IoU by day); measured 16.7 / 67.1, 11.7 / 69.2
    "tiny": (8.0, 50.0),
    "tiny-camera-only": (5.0, 50.0),
}


@pytest.fixture(scope="module")
def held_out() -> list:
    spec = SimStreamSpec(("urban_grid", "highway", "unprotected_turn"), 6, EVAL_SEED_OFFSET + 901, (112, 224))
    return list(sim_frames(spec))


def _scores(model, pairs, corruption: str | None = None) -> dict:  # noqa: ANN001
    acc = IoUAccumulator(model.output_grid)
    for frame, target in pairs:
        if corruption:
            frame = get_corruption(corruption)(frame, 3, seed=0)
        acc.update(predict(model, [frame])[0], target, frame.condition)
    return acc.result()


@pytest.mark.parametrize("name", sorted(SHIPPED_WEIGHTS))
def test_shipped_checkpoint_is_small_and_loads_as_its_preset(name: str) -> None:
    path = shipped_weights(name)
    assert path is not None, f"bevcar/{SHIPPED_WEIGHTS[name]} is missing from the package"
    assert path.stat().st_size < 20e6
    model, line = load_model(name)
    assert "UNTRAINED" not in line and "trained" in line
    assert model.config == get_config(name)


@pytest.mark.parametrize("name", sorted(SHIPPED_WEIGHTS))
def test_shipped_model_segments_held_out_frames(name: str, held_out: list) -> None:
    model, _ = load_model(name)
    res = _scores(model, held_out)
    veh_floor, driv_floor = FLOORS[name]
    assert res["vehicle_iou"] >= veh_floor, res["vehicle_iou"]
    assert res["map_iou"]["drivable_area"] >= driv_floor, res["map_iou"]
    assert np.isfinite(list(res["vehicle_iou_rings"].values())).all()


def test_radar_keeps_vehicles_at_night(held_out: list) -> None:
    """The paper's finding on the shipped pair: night costs camera-only far more vehicle IoU."""
    drops = {}
    for name in ("tiny", "tiny-camera-only"):
        model, _ = load_model(name)
        drops[name] = _scores(model, held_out)["vehicle_iou"] - _scores(model, held_out, "night")["vehicle_iou"]
    assert drops["tiny-camera-only"] > max(2.0 * drops["tiny"], 5.0), drops
