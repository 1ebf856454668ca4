"""The checkpoints shipped in bevcar/weights: small, loadable, and they really segment.

Scores are measured on held-out simulator seeds (evaluation seeds, never used for training);
the floors sit well below the model card's figures so noise in a few frames cannot fail them,
while untrained weights (prior-initialised: no cell above threshold, IoU 0) fail every one.
"""

from __future__ import annotations

import numpy as np
import pytest

from bevcar.network.checkpoint import SHIPPED_WEIGHTS, load_model, shipped_weights
from bevcar.network.config import get_config
from bevcar.predictor import predict
from metrics.iou import IoUAccumulator
from corruptions import get_corruption
from sim.frame_source import EVAL_SEED_OFFSET, SimStreamSpec, sim_frames

# preset -> (vehicle IoU by day, drivable-area IoU by day) floors. The shipped weights score
# tiny 33.9 / 82.3 and tiny-camera-only 11.2 / 69.4 on the six held-out frames below (2 per
# scenario); night@3 leaves them 29.3 and 0.0 vehicle IoU (the model card has the full tables).
FLOORS = {
    "tiny": (15.0, 60.0),
    "tiny-camera-only": (3.0, 55.0),
}
HELD_OUT_SCENARIOS = ("urban_grid", "highway", "unprotected_turn")


@pytest.fixture(scope="module")
def held_out() -> list:
    """Two frames from each of three scenarios (one held-out episode each), not six of one drive."""
    spec = SimStreamSpec(HELD_OUT_SCENARIOS, 6, EVAL_SEED_OFFSET + 901, (112, 224), frames_per_episode=2)
    pairs = list(sim_frames(spec))
    assert {f.meta["scenario"] for f, _ in pairs} == set(HELD_OUT_SCENARIOS)
    return pairs


def _scores(model, pairs, corruption: str | None = None) -> dict:  # noqa: ANN001
    acc = IoUAccumulator(model.output_grid)
    for frame, target in pairs:
        if corruption:
            frame = get_corruption(corruption)(frame, 3, seed=0)
        acc.update(predict(model, [frame])[0], target, frame.condition)
    return acc.result()


@pytest.fixture(scope="module")
def scores(held_out: list) -> dict:
    """(preset, run) -> IoU result, clean and night@3, computed once for the module."""
    out = {}
    for name in SHIPPED_WEIGHTS:
        model, _ = load_model(name)
        out[name, "clean"] = _scores(model, held_out)
        out[name, "night"] = _scores(model, held_out, "night")
    return out


@pytest.mark.parametrize("name", sorted(SHIPPED_WEIGHTS))
def test_shipped_checkpoint_is_small_and_loads_as_its_preset(name: str) -> None:
    path = shipped_weights(name)
    assert path is not None, f"bevcar/{SHIPPED_WEIGHTS[name]} is missing from the package"
    assert path.stat().st_size < 20e6
    model, line = load_model(name)
    assert "UNTRAINED" not in line and "trained" in line
    assert model.config == get_config(name)


@pytest.mark.parametrize("name", sorted(SHIPPED_WEIGHTS))
def test_shipped_model_segments_held_out_frames(name: str, scores: dict) -> None:
    res = scores[name, "clean"]
    veh_floor, driv_floor = FLOORS[name]
    assert res["vehicle_iou"] >= veh_floor, res["vehicle_iou"]
    assert res["map_iou"]["drivable_area"] >= driv_floor, res["map_iou"]
    assert np.isfinite(list(res["vehicle_iou_rings"].values())).all()


def test_radar_keeps_vehicles_at_night(scores: dict) -> None:
    """The paper's finding on the shipped pair: night takes a far larger share of camera-only's
    vehicle IoU than of camera + radar's, and camera + radar keeps most of its own.

    Relative, not in points (as mRR in docs/corruptions.md): a camera-only model with few points
    by day can lose them all while camera + radar loses as many of far more, so a points rule
    would measure camera-only's weakness by day, not its night robustness. The points rule is
    reported on the held-out networks (benchmarks/heldout_eval.py, model card)."""
    kept = {n: scores[n, "night"]["vehicle_iou"] / scores[n, "clean"]["vehicle_iou"] for n in SHIPPED_WEIGHTS}
    lost = {n: 1.0 - k for n, k in kept.items()}
    assert kept["tiny"] >= 0.6, kept
    assert lost["tiny-camera-only"] >= 2.0 * lost["tiny"] and lost["tiny-camera-only"] >= 0.5, lost


def test_drivable_ring_breakdown_counts_every_target_cell_and_falls_with_distance() -> None:
    """benchmarks/drivable_rings.py (the model card's "where drivable area is lost"): its rings
    cover the grid once, and the shipped `tiny` finds the road near the ego better than far out."""
    import importlib.util
    from pathlib import Path

    from bevcontract import MAP_CLASSES

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "drivable_rings.py"
    spec = importlib.util.spec_from_file_location("drivable_rings", path)
    assert spec is not None and spec.loader is not None
    rings = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rings)
    model, _ = load_model("tiny")
    # the DRT city, where the far rings are lost (model card: 79 / 65 / 33 on 6 frames); on the
    # Ingolstadt centre the model finds the far road nearly as well as the near one (78 / 78 / 67)
    pairs = rings.net_frames(rings.NETS[0], 2, EVAL_SEED_OFFSET + 7, model.config.image_hw)
    counts = rings.ring_counts(model, pairs)  # (3 rings, tp/fp/fn)
    true_cells = sum(int(t.map[MAP_CLASSES.index("drivable_area")].sum()) for _, t in pairs)
    assert int(counts[:, 0].sum() + counts[:, 2].sum()) == true_cells  # every target cell in one ring
    iou = counts[:, 0] / counts.sum(axis=1)
    assert iou[0] > iou[2], iou


def test_vehicle_grid_ceiling_on_known_boxes() -> None:
    """benchmarks/vehicle_grid_ceiling.py (the model card's 91.0): a car-sized box survives the
    1 m grid almost whole, a lone 0.5 m cell cannot be represented at all."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "vehicle_grid_ceiling.py"
    spec = importlib.util.spec_from_file_location("vehicle_grid_ceiling", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    valid = np.ones((40, 40), dtype=bool)
    car = np.zeros((40, 40), dtype=bool)
    car[10:19, 20:24] = True  # 4.5 m x 2 m at 0.5 m, starting on an odd row (not 1 m aligned)
    i, u = mod.ceiling_counts(car, valid)
    assert u >= car.sum() and 0.7 <= i / u < 1.0, (i, u)
    dot = np.zeros((40, 40), dtype=bool)
    dot[5, 5] = True
    assert mod.ceiling_counts(dot, valid) == (0, 1)
