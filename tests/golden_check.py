"""Run this project's BEVCar on an official golden fixture and compare (used by test_golden.py).

Works on the shipped subset (``tests/fixtures/golden``, see its ``make.py``) and on the full set
(``../shared/fixtures/official-golden``). Every comparison is against numbers the official code
produced: stored arrays, or the sha256 digests the official run recorded (weights, the
``rgb_camXs`` network input, the rule images).

Usage as a script: python tests/golden_check.py PATH/TO/config.npz
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from golden_rule import rule_images, rule_radar, rule_state_dict  # noqa: E402

from bevcontract import (  # noqa: E402
    MODEL_CAMERA_ORDER,
    RADAR_FIELD_INDEX,
    RADAR_NAMES,
    RadarPoints,
    SensorFrame,
    make_rigid,
    quaternion_wxyz_to_matrix,
)
from bevcar.data.pipeline import camera_inputs, pad_radar, radar_to_mem, resize_images, voxelize_radar  # noqa: E402
from bevcar.models.bevcar_adapter import BEVCarModel  # noqa: E402
from bevcar.models.registry import CheckedModel  # noqa: E402
from bevcar.network.checkpoint import load_checkpoint  # noqa: E402

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference"
#: The network input size of the golden runs and the native nuScenes image size of the rig.
NET_HW, NATIVE_HW = (448, 896), (900, 1600)


def tolerance_report(actual: np.ndarray, golden: np.ndarray, std: float) -> dict[str, float | bool]:
    """RULE.md section 4's recommended test: mean, 99 % band and max guard."""
    s = max(1.0, float(std))
    d = np.abs(actual.astype(np.float64) - golden.astype(np.float64))
    frac = float(np.mean(d <= 2e-4 * s + 2e-4 * np.abs(golden)))
    ok = bool(d.mean() <= 5e-5 * s and frac >= 0.99 and d.max() <= 2e-2 * s)
    return {"mean": float(d.mean()), "max": float(d.max()), "frac_within": frac, "ok": ok}


def load_fixture(npz_path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any], dict[str, Any]]:
    """Arrays, sidecar and checkpoint manifest of one fixture (shipped subset or full set)."""
    meta = json.loads(npz_path.with_suffix(".json").read_text())
    z = dict(np.load(npz_path))
    if "state_dict" in meta:  # shipped subset: the manifest's key list travels in the sidecar
        manifest = {"state_dict": meta["state_dict"]}
    else:
        manifest = json.loads((REFERENCE / f"bevcar-checkpoint-manifest-{meta['configuration']}.json").read_text())
    return z, meta, manifest


def frame_from_fixture(z: dict[str, np.ndarray], images: np.ndarray) -> SensorFrame:
    """A contract SensorFrame from the raw rule inputs (dataset camera order, 1600x900 intrinsics).

    ``images`` are already at 448 x 896 (the rule skips the JPEG resize); the intrinsics stay at
    1600 x 900 as in the dataset, and ``network_intrinsics`` scales them the product's way.
    """
    ego_T_cam = np.stack(
        [make_rigid(quaternion_wxyz_to_matrix(q), t) for q, t in zip(z["raw_cam_rotation_wxyz"], z["raw_cam_translation_m"])]
    )
    if "raw_radar_points_ego" in z:
        pts = z["raw_radar_points_ego"].T.astype(np.float32)
    else:
        pts = np.zeros((0, 19), np.float32)
    radar = RadarPoints(pts, np.zeros(len(pts), np.int8), np.zeros(len(pts), np.int8))
    return SensorFrame(
        images=images,
        pix_T_cam=z["raw_cam_K_1600x900"].astype(np.float64),
        ego_T_cam=ego_T_cam,
        radar=radar,
        ego_T_radar=np.tile(np.eye(4), (len(RADAR_NAMES), 1, 1)),
        world_T_ego=np.eye(4),
        timestamp_us=0,
        frame_id="golden",
    )


def network_intrinsics(pix_T_cam_native: np.ndarray) -> np.ndarray:
    """(6, 3, 3) float32 intrinsics at 448 x 896 through the product's resize (from 1600 x 900)."""
    placeholder = np.zeros((len(pix_T_cam_native), *NATIVE_HW, 3), np.uint8)
    return resize_images(placeholder, pix_T_cam_native, NET_HW)[1]


def _digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def _cmp(actual: np.ndarray, golden: np.ndarray, std: float | None = None, atol: float | None = None, rtol: float = 0.0) -> dict:
    """Shape check, then the RULE.md tolerance (std given) or |d| <= atol + rtol |golden| everywhere."""
    if actual.shape != golden.shape:
        return {"ok": False, "error": f"shape {actual.shape} vs golden {golden.shape}"}
    if std is not None:
        return tolerance_report(actual, golden, std)
    d = np.abs(actual.astype(np.float64) - golden.astype(np.float64))
    bound = float(atol or 0.0) + rtol * np.abs(golden.astype(np.float64))
    return {"ok": bool((d <= bound).all()), "max": float(d.max()) if d.size else 0.0}


def _digest_report(actual: np.ndarray, expected: str) -> dict:
    got = _digest(actual)
    return {"ok": got == expected, "sha256": got[:16], "official": expected[:16]}


def subsample(a: np.ndarray, info: dict) -> np.ndarray:
    """Apply the official subsample of a stored intermediate, then the shipped subset's cut."""
    for key in ("subsample", "repo_subsample"):
        for axis, idx in info.get(key, {}).get("kept_indices_per_axis", {}).items():
            a = np.take(a, idx, axis=int(axis))
    return a


def check_inputs(z: dict[str, np.ndarray], meta: dict[str, Any]) -> tuple[np.ndarray, dict[str, dict]]:
    """Regenerate the rule images (and radar) and check them against the official ones."""
    seed = int(meta.get("input_seed", 0))
    images = rule_images(seed)
    reports: dict[str, dict] = {}
    if "raw_images_u8" in z:
        reports["raw_images_rule"] = _cmp(images, z["raw_images_u8"], atol=0)
    else:
        reports["raw_images_rule"] = _digest_report(images, meta["arrays"]["raw_images_u8"]["sha256_stored"])
    if "raw_radar_points_ego" in z:
        points, sizes = rule_radar(seed)
        reports["raw_radar_rule"] = _cmp(points, z["raw_radar_points_ego"], atol=0)
        reports["raw_radar_cluster_sizes"] = _cmp(sizes, z["raw_radar_cluster_sizes"], atol=0)
    return images, reports


def check_pipeline(
    frame: SensorFrame, z: dict[str, np.ndarray], meta: dict[str, Any], use_radar: bool
) -> tuple[dict[str, dict], dict[str, np.ndarray]]:
    """Our data pipeline from the raw inputs against every stored ``pipe_*`` and ``fwd_*`` array."""
    reports: dict[str, dict] = {}
    K = network_intrinsics(frame.pix_T_cam)
    reports["pipe_intrins_dataset_order"] = _cmp(K, z["pipe_intrins_dataset_order"][:, :3, :3], atol=0, rtol=1e-7)
    reports["pipe_rots_dataset_order"] = _cmp(frame.ego_T_cam[:, :3, :3].astype(np.float32), z["pipe_rots_dataset_order"], atol=1e-7)
    reports["pipe_trans_dataset_order"] = _cmp(frame.ego_T_cam[:, :3, 3].astype(np.float32), z["pipe_trans_dataset_order"], atol=1e-6)
    velo_T_cams = frame.ego_T_cam[list(MODEL_CAMERA_ORDER)].astype(np.float32)
    reports["pipe_velo_T_cams"] = _cmp(velo_T_cams, z["pipe_velo_T_cams"][0], atol=1e-6)
    rgb, pix, cam0 = camera_inputs(frame.replace(pix_T_cam=K.astype(np.float64)), NET_HW)
    reports["pipe_rgb_camXs"] = _digest_report(rgb[None], meta["rgb_camXs"]["sha256"])
    reports["pipe_pix_T_cams"] = _cmp(pix, z["fwd_pix_T_cams"][0], atol=0, rtol=1e-7)
    reports["pipe_cam0_T_camXs"] = _cmp(cam0, z["fwd_cam0_T_camXs"][0], atol=1e-5)
    ours = {"rgb": rgb}
    if use_radar:
        padded = pad_radar(frame.radar.points.astype(np.float32))
        reports["pipe_radar_data_padded"] = _cmp(padded, z["pipe_radar_data_padded"], atol=0)
        xyz_cam0, xyz_mem = radar_to_mem(padded, frame.ego_T_ref())
        # 1e-4 m / 2e-4 voxel: a few float32 ulps at 60 m / 200 voxels; a 1 cm shift is 100x that.
        reports["pipe_rad_xyz_cam0"] = _cmp(xyz_cam0, z["pipe_rad_xyz_cam0"][0], atol=1e-4)
        reports["pipe_rad_xyz_mem"] = _cmp(xyz_mem, z["pipe_rad_xyz_mem"][0], atol=2e-4)
        i0 = RADAR_FIELD_INDEX["rcs"]
        vf, vc, nv = voxelize_radar(xyz_mem, np.ascontiguousarray(padded[i0 : i0 + 3].T))
        reports["pipe_voxel_count"] = {"ok": nv == int(z["fwd_rad_num_voxels"][0]), "ours": nv}
        reports["pipe_voxel_coords"] = _cmp(vc, z["fwd_rad_voxel_coords"][0], atol=0)
        reports["pipe_voxel_features"] = _cmp(vf, z["fwd_rad_voxel_features"][0], atol=1e-4)
    return reports, ours


def _hooks(model: torch.nn.Module, captured: dict[str, Any]) -> list:
    """Forward hooks on the modules the official intermediates were caught at."""

    def out_hook(name: str, pick: int | None = None):
        def f(_m, _i, o):
            captured[name] = o if pick is None else o[pick]
        return f

    def in_hook(name: str):
        def f(_m, i):
            captured[name] = i[0]
        return f

    cfg = model.config
    hooks = [model.imgs_bev_compressor.register_forward_pre_hook(in_hook("int_lift_feat_bev_hc")),
             model.imgs_bev_compressor.register_forward_hook(out_hook("int_img_bev_init")),
             model.self_attn_layers_encoder[0].register_forward_pre_hook(in_hook("int_lift_query_init")),
             model.norm3_layers_encoder[0].register_forward_hook(out_hook("int_lift_block0_out")),
             model.norm3_layers_encoder[-1].register_forward_hook(out_hook("int_lift_out")),
             model.feat_enc_dec.register_forward_hook(out_hook("int_bev_encdec_out"))]  # fmt: skip
    if cfg.image_encoder == "dinov2_vitb14":
        hooks.append(model.encoder.register_forward_hook(out_hook("int_adapter_f4", 3)))
        for i, lvl in enumerate((4, 8, 16, 32)):
            hooks.append(getattr(model, f"img_feats_compr_{lvl}").register_forward_hook(out_hook(f"int_img_level{i}")))
    else:
        for i in range(4):
            hooks.append(model.encoder.register_forward_hook(out_hook(f"int_img_level{i}", i)))
    if cfg.use_radar:
        hooks += [model.radar_encoder.svfe.register_forward_hook(out_hook("int_radar_svfe")),
                  model.radar_encoder.register_forward_hook(out_hook("int_radar_bev")),
                  model.image_based_query_attention.register_forward_hook(out_hook("int_radar_guided_init")),
                  model.norm3_layers_fuser[-1].register_forward_hook(out_hook("int_fuse_out"))]  # fmt: skip
    return hooks


def check_geometry(model: torch.nn.Module, z: dict[str, np.ndarray]) -> dict[str, dict]:
    """The camera reference points and masks the forward used, against the official ``geom_*``."""
    cache = model.__dict__.get("_geometry_cache", {})
    entries = [v for k, v in cache.items() if k[0] == "cross"]
    if len(entries) != 1:
        return {"geom_reference_points_cam_sub": {"ok": False, "error": f"{len(entries)} cross-attention geometries cached"}}
    ref, mask, _ = entries[0]  # (S, B, Z*X, Y, 2), (S, B, Z*X, Y)
    ref_sub = ref[:, 0, ::100].numpy()
    mask_any = mask[:, 0].any(-1).numpy().astype(np.uint8)
    # Points behind a camera reach |u/W| ~ 5e5 (depth clamped to 1e-4): relative float32 tolerance.
    return {
        "geom_reference_points_cam_sub": _cmp(ref_sub, z["geom_reference_points_cam_sub"], atol=1e-5, rtol=1e-5),
        "geom_bev_mask_any": _cmp(mask_any, z["geom_bev_mask_any"], atol=0),
    }


def run(npz_path: Path, *, protocol: bool = True) -> dict[str, dict]:
    """Compare inputs, pipeline steps, geometry, intermediates and logits; returns name -> report.

    ``protocol``: also run the frame through the model protocol (a second full forward) and
    compare its probabilities with the golden logits' sigmoid."""
    z, meta, manifest = load_fixture(npz_path)
    cfg_name = meta["configuration"]
    reports: dict[str, dict] = {}

    sd = rule_state_dict(manifest)
    h = hashlib.sha256()
    for t in sd.values():
        h.update(t.contiguous().numpy().tobytes())
    reports["weights_sha256_all"] = {"ok": h.hexdigest() == meta["weights"]["sha256_all"], "sha256": h.hexdigest()[:16]}
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "model-000050000.pth"
        torch.save({"model_state_dict": sd, "optimizer_state_dict": {}, "scheduler_state_dict": {}}, ckpt)
        model, _ = load_checkpoint(ckpt, cfg_name)
    del sd

    images, rep = check_inputs(z, meta)
    reports.update(rep)
    frame = frame_from_fixture(z, images)
    rep, ours = check_pipeline(frame, z, meta, model.config.use_radar)
    reports.update(rep)

    # ---- forward: our rgb (digest-checked above), the stored forward arguments (RULE.md 4)
    radar = None
    if model.config.use_radar:
        stored = (z["fwd_rad_voxel_features"][0], z["fwd_rad_voxel_coords"][0], z["fwd_rad_num_voxels"])
        radar = tuple(torch.from_numpy(a)[None] for a in stored)
    captured: dict[str, Any] = {}
    hooks = _hooks(model, captured)
    with torch.no_grad():
        rgb = torch.from_numpy(ours["rgb"])[None].contiguous()
        pix_T, cam0_T = torch.from_numpy(z["fwd_pix_T_cams"]), torch.from_numpy(z["fwd_cam0_T_camXs"])
        logits = model(rgb, pix_T, cam0_T, radar)  # type: ignore[arg-type]
    for hk in hooks:
        hk.remove()
    reports["out_logits"] = _cmp(logits.numpy(), z["out_logits"], meta["arrays"]["out_logits"]["stats"]["std"])
    reports.update(check_geometry(model, z))  # before the protocol run below adds its own geometry
    # ---- the same frame through the model protocol, the one inference path of every job: our
    # pipeline from the raw frame (intrinsics at the network size), sigmoid probabilities
    if protocol:
        checked = CheckedModel(BEVCarModel(model, {}), cfg_name, {}, {"kind": "preset", "name": cfg_name})
        probs = checked.predict([frame.replace(pix_T_cam=network_intrinsics(frame.pix_T_cam).astype(np.float64))])
        golden_probs = 1.0 / (1.0 + np.exp(-z["out_logits"].astype(np.float64)))
        reports["protocol_probs"] = _cmp(probs, golden_probs, meta["arrays"]["out_logits"]["stats"]["std"])
    nv = int(z["fwd_rad_num_voxels"][0]) if "fwd_rad_num_voxels" in z else 0
    expected = {k for k in z if k.startswith("int_")}
    for name in sorted(expected):
        if name not in captured:
            reports[name] = {"ok": False, "error": "no hook captured this intermediate"}
            continue
        a = captured[name].numpy()
        if name == "int_radar_svfe":
            a = a[:, :nv]
        info = meta["arrays"][name]
        reports[name] = _cmp(subsample(a, info), z[name], info["stats_full_tensor"]["std"])
    return reports


if __name__ == "__main__":
    torch.set_num_threads(2)
    for name, rep in run(Path(sys.argv[1])).items():
        print(f"{name:30s} {rep}")
