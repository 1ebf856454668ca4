"""Run this project's BEVCar on an official golden fixture and compare (used by test_golden.py).

Usage as a script: python tests/golden_check.py PATH/TO/config.npz
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from golden_rule import rule_state_dict  # noqa: E402

from bevcar.network.checkpoint import load_checkpoint  # noqa: E402
from bevcar.contract import RADAR_NAMES, RadarPoints, SensorFrame, make_rigid, quaternion_wxyz_to_matrix  # noqa: E402
from bevcar.data.pipeline import camera_inputs, radar_inputs  # noqa: E402

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference"


def tolerance_report(actual: np.ndarray, golden: np.ndarray, std: float) -> dict[str, float | bool]:
    """RULE.md section 4's recommended test: mean, 99 % band and max guard."""
    s = max(1.0, float(std))
    d = np.abs(actual.astype(np.float64) - golden.astype(np.float64))
    frac = float(np.mean(d <= 2e-4 * s + 2e-4 * np.abs(golden)))
    ok = bool(d.mean() <= 5e-5 * s and frac >= 0.99 and d.max() <= 2e-2 * s)
    return {"mean": float(d.mean()), "max": float(d.max()), "frac_within": frac, "ok": ok}


def frame_from_fixture(z: dict[str, np.ndarray]) -> SensorFrame:
    """Build a contract SensorFrame from the raw rule inputs (dataset camera order)."""
    K = z["raw_cam_K_1600x900"].astype(np.float64)
    ego_T_cam = np.stack(
        [make_rigid(quaternion_wxyz_to_matrix(q), t) for q, t in zip(z["raw_cam_rotation_wxyz"], z["raw_cam_translation_m"])]
    )
    if "raw_radar_points_ego" in z:
        pts = z["raw_radar_points_ego"].T.astype(np.float32)
    else:
        pts = np.zeros((0, 19), np.float32)
    radar = RadarPoints(pts, np.zeros(len(pts), np.int8), np.zeros(len(pts), np.int8))
    return SensorFrame(
        images=z["raw_images_u8"],  # already at 448 x 896; intrinsics still at 1600 x 900
        pix_T_cam=K * np.array([[896 / 1600], [448 / 900], [1]]),
        ego_T_cam=ego_T_cam,
        radar=radar,
        ego_T_radar=np.tile(np.eye(4), (len(RADAR_NAMES), 1, 1)),
        world_T_ego=np.eye(4),
        timestamp_us=0,
        frame_id="golden",
    )


def run(npz_path: Path) -> dict[str, dict]:
    """Compare pipeline steps, logits and intermediates; returns name -> report."""
    meta = json.loads(npz_path.with_suffix(".json").read_text())
    cfg_name = meta["configuration"]
    z = dict(np.load(npz_path))
    manifest = json.loads((REFERENCE / f"bevcar-checkpoint-manifest-{cfg_name}.json").read_text())
    sd = rule_state_dict(manifest)
    reports: dict[str, dict] = {}

    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "model-000050000.pth"
        torch.save({"model_state_dict": sd, "optimizer_state_dict": {}, "scheduler_state_dict": {}}, ckpt)
        model, _ = load_checkpoint(ckpt, cfg_name)

    # ---- data pipeline: our own code from the raw inputs
    frame = frame_from_fixture(z)
    # The rule scales the 1600x900 intrinsics by float32 factors; feed K at 1600x900 so our resize
    # path does that scaling (images are declared 1600x900 and then "resized" by the identity).
    frame_native = frame.replace(pix_T_cam=z["raw_cam_K_1600x900"].astype(np.float64))
    rgb, pix, cam0 = camera_inputs_from_native(frame_native)
    reports["pipe_intrins"] = _cmp(pix[:, :3, :3], z["fwd_pix_T_cams"][0, :, :3, :3], 0, exact_tol=1e-5)
    reports["pipe_cam0_T_camXs"] = _cmp(cam0, z["fwd_cam0_T_camXs"][0], 0, exact_tol=1e-5)
    radar = None
    if model.config.use_radar:
        vf, vc, nv = radar_inputs(frame)
        reports["pipe_voxel_count"] = {"ok": int(nv) == int(z["fwd_rad_num_voxels"][0]), "ours": int(nv)}
        reports["pipe_voxel_coords"] = _cmp(vc, z["fwd_rad_voxel_coords"][0], 0, exact_tol=0)
        reports["pipe_voxel_features"] = _cmp(vf, z["fwd_rad_voxel_features"][0], 0, exact_tol=1e-4)
        radar = tuple(torch.from_numpy(a)[None] for a in (z["fwd_rad_voxel_features"][0], z["fwd_rad_voxel_coords"][0], z["fwd_rad_num_voxels"]))
    images = torch.from_numpy(z["raw_images_u8"]).float().div(255.0)
    rgb_t = images.permute(0, 3, 1, 2).contiguous()[[1, 0, 2, 3, 4, 5]][None] - 0.5
    reports["pipe_rgb"] = _cmp(rgb, rgb_t[0].numpy(), 0, exact_tol=0)

    # ---- forward on the stored forward arguments, with hooks for intermediates
    captured: dict[str, torch.Tensor] = {}

    def out_hook(name):
        def f(_m, _i, o):
            captured[name] = o[3] if name == "int_adapter_f4" else o
        return f

    def in_hook(name):
        def f(_m, i):
            captured[name] = i[0]
        return f

    hooks = [model.imgs_bev_compressor.register_forward_pre_hook(in_hook("int_lift_feat_bev_hc")),
             model.imgs_bev_compressor.register_forward_hook(out_hook("int_img_bev_init")),
             model.self_attn_layers_encoder[0].register_forward_pre_hook(in_hook("int_lift_query_init")),
             model.norm3_layers_encoder[0].register_forward_hook(out_hook("int_lift_block0_out")),
             model.norm3_layers_encoder[-1].register_forward_hook(out_hook("int_lift_out")),
             model.feat_enc_dec.register_forward_hook(out_hook("int_bev_encdec_out"))]
    if model.config.image_encoder == "dinov2_vitb14":
        hooks.append(model.encoder.register_forward_hook(out_hook("int_adapter_f4")))
    if model.config.use_radar:
        hooks += [model.radar_encoder.svfe.register_forward_hook(out_hook("int_radar_svfe")),
                  model.radar_encoder.register_forward_hook(out_hook("int_radar_bev")),
                  model.image_based_query_attention.register_forward_hook(out_hook("int_radar_guided_init")),
                  model.norm3_layers_fuser[-1].register_forward_hook(out_hook("int_fuse_out"))]
    with torch.no_grad():
        pix_T = torch.from_numpy(z["fwd_pix_T_cams"])
        cam0_T = torch.from_numpy(z["fwd_cam0_T_camXs"])
        feats = model.encode_images(rgb_t)
        for i, lvl in enumerate(feats.levels):
            captured[f"int_img_level{i}"] = lvl
        logits = model.forward_from_features(feats, pix_T, cam0_T, radar)  # type: ignore[arg-type]
    for h in hooks:
        h.remove()
    reports["out_logits"] = _cmp(logits.numpy(), z["out_logits"], meta["arrays"]["out_logits"]["stats"]["std"])
    nv = int(z["fwd_rad_num_voxels"][0]) if "fwd_rad_num_voxels" in z else 0
    for name, t in captured.items():
        if name not in z:
            continue
        a = t.numpy()
        info = meta["arrays"][name]
        if name == "int_radar_svfe":
            a = a[:, :nv]
        for axis, idx in info.get("subsample", {}).get("kept_indices_per_axis", {}).items():
            a = np.take(a, idx, axis=int(axis))
        reports[name] = _cmp(a, z[name], info["stats_full_tensor"]["std"])
    return reports


def camera_inputs_from_native(frame: SensorFrame):
    """camera_inputs with 1600x900 intrinsics on images already at 448x896 (the rule's shortcut)."""
    from bevcar.data.pipeline import resize_images  # noqa: F401  (documented path of the scaling)

    K = frame.pix_T_cam.astype(np.float32).copy()
    sx, sy = np.float32(896 / 1600), np.float32(448 / 900)
    K[:, 0, 0] *= sx
    K[:, 0, 2] *= sx
    K[:, 1, 1] *= sy
    K[:, 1, 2] *= sy
    return camera_inputs(frame.replace(pix_T_cam=K.astype(np.float64)), (448, 896))


def _cmp(actual: np.ndarray, golden: np.ndarray, std: float, exact_tol: float | None = None) -> dict:
    if actual.shape != golden.shape:
        return {"ok": False, "error": f"shape {actual.shape} vs golden {golden.shape}"}
    if exact_tol is not None:
        d = float(np.max(np.abs(actual.astype(np.float64) - golden.astype(np.float64)))) if actual.size else 0.0
        return {"ok": d <= exact_tol, "max": d}
    return tolerance_report(actual, golden, std)


if __name__ == "__main__":
    torch.set_num_threads(2)
    for name, rep in run(Path(sys.argv[1])).items():
        print(f"{name:28s} {rep}")
