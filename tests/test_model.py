"""Network behaviour that must hold for every config: shapes, conventions, bad input, training."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bevcar.network.config import PRESETS, BEVCarConfig, get_config
from bevcontract import DEFAULT_GRID, BEVTarget, RadarPoints, make_rigid, quaternion_wxyz_to_matrix
from bevcar.network.deform_attn import MSDeformAttn, bev_reference_points, ms_deform_attn_core
from bevcar.predictor import batch_to_tensors, predict
from bevcar.network.losses import bevcar_loss
from bevcar.network.model import BEVCar, ModelInputError
from bevcar.data.pipeline import collate, collate_targets
from conftest import synthetic_frame


@pytest.fixture(scope="module")
def tiny() -> BEVCar:
    torch.manual_seed(0)
    return BEVCar(get_config("tiny")).eval()


def test_tiny_forward_shape_and_range(tiny: BEVCar) -> None:
    probs = predict(tiny, [synthetic_frame()])
    assert probs.shape == (1, 8, 200, 200)
    assert np.isfinite(probs).all() and probs.min() >= 0 and probs.max() <= 1


def _tensors(model: BEVCar, frames: list) -> tuple:
    return batch_to_tensors(collate(frames, model.config.image_hw, model.grid))


def test_non_reference_cameras_can_be_listed_in_any_order(tiny: BEVCar) -> None:
    """The BEV is a masked mean over cameras: reordering cameras 1-5 together with their
    calibration must not move the logits beyond float32 summation order, while pairing the
    images with the wrong calibration must (so the check has teeth)."""
    rgb, pix, cam0, radar = _tensors(tiny, [synthetic_frame()])
    perm = [0, 3, 1, 5, 2, 4]  # the reference camera stays in slot 0: it defines the BEV frame
    with torch.no_grad():
        base = tiny(rgb, pix, cam0, radar)
        reordered = tiny(rgb[:, perm], pix[:, perm], cam0[:, perm], radar)
        mismatched = tiny(rgb[:, perm], pix, cam0, radar)
    assert (reordered - base).abs().max() < 1e-4
    assert (mismatched - base).abs().max() > 1e-2


def test_batch_elements_do_not_mix(tiny: BEVCar) -> None:
    """Two frames in one batch give each frame's own logits (eval mode, same rig)."""
    frames = [synthetic_frame(seed=1), synthetic_frame(seed=2)]
    with torch.no_grad():
        pair = tiny(*_tensors(tiny, frames))
        alone = [tiny(*_tensors(tiny, [f])) for f in frames]
    for i in range(2):
        assert (pair[i] - alone[i][0]).abs().max() < 1e-4
    assert (alone[0] - alone[1]).abs().max() > 1e-2


def test_geometry_cache_follows_a_new_calibration(tiny: BEVCar) -> None:
    """The lifting geometry is cached per rig: after a forward with one rig, a turned camera must
    give the logits a model that never saw the first rig computes, not the stale ones."""
    frame = synthetic_frame()
    turned = frame.ego_T_cam.copy()
    turned[3] = turned[3] @ make_rigid(quaternion_wxyz_to_matrix(np.array([np.cos(0.1), 0.0, np.sin(0.1), 0.0])), np.zeros(3))
    other = frame.replace(ego_T_cam=turned)
    fresh = BEVCar(tiny.config).eval()
    fresh.load_state_dict(tiny.state_dict())
    with torch.no_grad():
        first = tiny(*_tensors(tiny, [frame]))
        after = tiny(*_tensors(tiny, [other]))
        expected = fresh(*_tensors(fresh, [other]))
    torch.testing.assert_close(after, expected, rtol=0, atol=1e-5)
    assert (after - first).abs().max() > 1e-3


def test_radar_outside_the_grid_changes_nothing(tiny: BEVCar) -> None:
    """Points beyond the 50 m grid are masked in voxelisation: adding them must not change the
    logits, while the same points moved inside the grid must."""
    frame = synthetic_frame(n_radar=100)
    extra = frame.radar.points[:50].copy()
    extra[:, 0] += np.where(extra[:, 0] >= 0, 80.0, -80.0)  # |x| > 80 m
    far = frame.replace(radar=RadarPoints(np.concatenate([frame.radar.points, extra]),
                                          np.zeros(150, np.int8), np.zeros(150, np.int8)))  # fmt: skip
    near_pts = extra.copy()
    near_pts[:, 0] = np.sign(near_pts[:, 0]) * 20.0
    near = frame.replace(radar=RadarPoints(np.concatenate([frame.radar.points, near_pts]),
                                           np.zeros(150, np.int8), np.zeros(150, np.int8)))  # fmt: skip
    with torch.no_grad():
        base = tiny(*_tensors(tiny, [frame]))
        with_far = tiny(*_tensors(tiny, [far]))
        with_near = tiny(*_tensors(tiny, [near]))
    torch.testing.assert_close(with_far, base, rtol=0, atol=0)
    assert (with_near - base).abs().max() > 1e-3


def test_radar_changes_output_of_fusion_model(tiny: BEVCar) -> None:
    a = predict(tiny, [synthetic_frame(n_radar=200)])
    b = predict(tiny, [synthetic_frame(n_radar=0)])
    assert np.abs(a - b).max() > 1e-4


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda r, p, c, rad: (r[:, :5], p, c, rad), "expects images"),
        (lambda r, p, c, rad: (r[..., :100], p, c, rad), "expects images"),
        (lambda r, p, c, rad: (r, p, c, None), "fuses radar"),
        (lambda r, p, c, rad: (r.clone().index_put_((torch.tensor([0]),), torch.tensor(float("nan"))), p, c, rad), "NaN"),
        (lambda r, p, c, rad: (r, p[:, :3], c, rad), "pix_T_cams"),
    ],
)
def test_bad_inputs_raise_clear_errors(tiny: BEVCar, mutate, message: str) -> None:
    batch = collate([synthetic_frame()], tiny.config.image_hw, tiny.grid)
    args = mutate(*batch_to_tensors(batch))
    with pytest.raises(ModelInputError, match=message):
        tiny(*args)


def test_transposed_reference_points() -> None:
    """With zero offsets, uniform weights and identity projections, query (10, 150) reads (150, 10)."""
    Z = X = 200
    attn = MSDeformAttn(8, 1, 1, 1)
    with torch.no_grad():
        attn.sampling_offsets.weight.zero_()
        attn.sampling_offsets.bias.zero_()
        for lin in (attn.value_proj, attn.output_proj):
            lin.weight.copy_(torch.eye(8))
            lin.bias.zero_()
    value = torch.randn(1, Z * X, 8)
    ref = bev_reference_points(Z, X, value.device, value.dtype)
    out = attn(value, ref, value, [(Z, X)])
    torch.testing.assert_close(out[0, 10 * X + 150], value[0, 150 * X + 10])


def test_core_samples_pixel_centres_bilinearly() -> None:
    """Location (x, y) normalised maps to pixel (x W - 0.5, y H - 0.5); outside reads zeros."""
    H, W = 4, 5
    v = torch.arange(H * W, dtype=torch.float32).view(1, H * W, 1, 1)
    locs = torch.tensor([[(2.5 / W, 1.5 / H), (2.0 / W, 1.5 / H), (-1.0, -1.0)]]).view(1, 3, 1, 1, 1, 2)
    w = torch.ones(1, 3, 1, 1, 1)
    out = ms_deform_attn_core(v, [(H, W)], locs, w)[0, :, 0]
    assert out.tolist() == pytest.approx([1 * W + 2, 1 * W + 1.5, 0.0])


def test_training_step_lowers_loss_on_fixed_batch() -> None:
    torch.manual_seed(0)
    model = BEVCar(get_config("tiny")).train()
    batch = collate([synthetic_frame()], model.config.image_hw, model.grid)
    rgb, pix, cam0, radar = batch_to_tensors(batch)
    veh = np.zeros((200, 200), np.uint8)
    veh[110:118, 95:100] = 1
    m = np.zeros((7, 200, 200), np.uint8)
    m[0, :, 80:120] = 1
    tgt = {k: torch.from_numpy(v) for k, v in collate_targets([BEVTarget(veh, m, np.ones_like(veh))]).items()}
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(4):
        loss, _ = bevcar_loss(model(rgb, pix, cam0, radar), tgt, model.ce_weight, model.fc_map_weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.8 * losses[0], losses


def test_config_round_trip_and_unknown_keys() -> None:
    for cfg in PRESETS.values():
        assert BEVCarConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="valid keys"):
        BEVCarConfig.from_dict({**PRESETS["tiny"].to_dict(), "num_layer": 2})
    with pytest.raises(ValueError, match="bev_downsample=3 must be >= 1 and divide"):
        BEVCarConfig.from_dict({**PRESETS["tiny"].to_dict(), "bev_downsample": 3})
    with pytest.raises(ValueError, match="choose one of"):
        get_config("bevcar-vit")


def test_grid_centres_match_official_convention() -> None:
    x, z = DEFAULT_GRID.cell_centres_ref()
    assert x[0] == pytest.approx(-49.75) and z[199] == pytest.approx(49.75)
    assert DEFAULT_GRID.height_centres_ref()[[0, 7]] == pytest.approx([-3.375, 5.375])
    np.testing.assert_allclose(DEFAULT_GRID.mem_T_ref()[:3, 3], [99.5, 2.7, 99.5])


def test_vehicle_bce_known_answer_and_pos_weight() -> None:
    """Logit 0 everywhere: BCE = ln 2 per cell, positives weighted by pos_weight, mean inside valid."""
    logits = torch.zeros(1, 8, 4, 4)
    veh = np.zeros((4, 4), np.uint8)
    veh[0, 0] = 1
    valid = np.ones((4, 4), np.uint8)
    valid[3] = 0  # 12 valid cells, one of them positive
    tgt = {k: torch.from_numpy(v) for k, v in collate_targets([BEVTarget(veh, np.zeros((7, 4, 4), np.uint8), valid)]).items()}
    zero = torch.tensor(0.0)
    for pw in (2.13, 10.0):
        total, parts = bevcar_loss(logits, tgt, zero, zero, pos_weight=pw)
        assert parts["vehicle_bce"] == pytest.approx(np.log(2) * (pw + 11) / 12, rel=1e-5)
    # focal at p = 0.5, target 0: (1 - 0.25) * ln2 * 0.5**3 per cell and class, summed over 7 classes
    assert parts["map_focal"] == pytest.approx(7 * 0.75 * np.log(2) * 0.125, rel=1e-5)
    assert float(total) == pytest.approx(20 * parts["map_focal"] + 10 * parts["vehicle_bce"], rel=1e-5)


def test_focal_loss_per_class_alpha_and_gamma_known_answers() -> None:
    """Per-class alpha and gamma (the sim recipe) against the closed form, class by class."""
    from bevcar.network.losses import SIM_MAP_ALPHA, SIM_MAP_GAMMA, sigmoid_focal_loss

    logit = float(np.log(0.35 / 0.65))  # p = 0.35 everywhere
    logits = torch.full((2, 7, 3, 3), logit)
    target = torch.zeros(2, 7, 3, 3)
    target[:, :, 0] = 1.0  # a third of the cells positive
    got = sigmoid_focal_loss(logits, target, SIM_MAP_ALPHA, SIM_MAP_GAMMA).numpy()
    for k, (a, g) in enumerate(zip(SIM_MAP_ALPHA, SIM_MAP_GAMMA)):
        pos = a * 0.65**g * -np.log(0.35)
        neg = (1 - a) * 0.35**g * -np.log(0.65)
        assert got[k] == pytest.approx((pos + 2 * neg) / 3, rel=1e-5), k
    # The drivable head's grey haze: a negative cell at p = 0.35 costs 10x more under the sim
    # recipe than under the official alpha 0.25, gamma 3.
    neg_sim = sigmoid_focal_loss(logits[:, :1, 1:], target[:, :1, 1:], 0.5, 1.0)
    neg_official = sigmoid_focal_loss(logits[:, :1, 1:], target[:, :1, 1:], 0.25, 3.0)
    assert float(neg_sim / neg_official) == pytest.approx(0.5 / (0.75 * 0.35**2), rel=1e-4)
    with pytest.raises(ValueError, match="gamma needs one value per class"):
        sigmoid_focal_loss(logits, target, 0.25, (1.0, 3.0))


def test_tiny_runs_on_a_coarse_grid_but_outputs_the_contract_grid(tiny: BEVCar) -> None:
    assert (tiny.grid.Z, tiny.grid.X) == (100, 100) and (tiny.output_grid.Z, tiny.output_grid.X) == (200, 200)
    probs = predict(tiny, [synthetic_frame()])
    assert probs.shape == (1, 8, 200, 200)
    # Radar voxelised on the 200 x 200 contract grid does not fit the 100 x 100 network grid.
    rgb, pix, cam0, radar = batch_to_tensors(collate([synthetic_frame(n_radar=200)], tiny.config.image_hw))
    with pytest.raises(ModelInputError, match="network grid"):
        tiny(rgb, pix, cam0, radar)
