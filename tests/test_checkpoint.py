"""Checkpoint loading: released-format state dicts from the manifests, strict errors, round trips."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from bevcar.network.checkpoint import CheckpointError, diff_state_dict, load_checkpoint, save_checkpoint
from bevcar.network.config import RELEASED, get_config
from bevcar.network.model import BEVCar
from bevcar.predictor import predict
from conftest import synthetic_frame

#: The released checkpoints' key lists (shape, dtype) travel in the shipped golden sidecars.
MANIFESTS = Path(__file__).resolve().parent / "fixtures" / "golden"


def manifest_state_dict(name: str) -> dict[str, torch.Tensor]:
    man = json.loads((MANIFESTS / f"{name}.json").read_text())["state_dict"]
    out = {}
    for k, v in man.items():
        dtype = torch.int64 if v["dtype"] == "int64" else torch.float32
        out[k] = torch.zeros(v["shape"], dtype=dtype)
    return out


@pytest.mark.parametrize("name", RELEASED)
def test_manifest_state_dict_fits_exactly(name: str) -> None:
    missing, unexpected, bad = diff_state_dict(manifest_state_dict(name), get_config(name))
    assert (missing, unexpected, bad) == ([], [], [])


@pytest.mark.parametrize("name", ["bevcar-resnet101"])
def test_released_file_loads_strictly_and_detects_config(tmp_path: Path, name: str) -> None:
    path = tmp_path / "model-000050000.pth"
    torch.save({"model_state_dict": manifest_state_dict(name), "optimizer_state_dict": {}}, path)
    model, meta = load_checkpoint(path)  # config inferred from the keys
    assert model.config.name == name and "released" in meta["source"]


def test_wrong_config_names_the_fitting_one(tmp_path: Path) -> None:
    path = tmp_path / "model.pth"
    torch.save({"model_state_dict": manifest_state_dict("bevcar-resnet101")}, path)
    with pytest.raises(CheckpointError, match="fits config 'bevcar-resnet101'"):
        load_checkpoint(path, "tiny")


def test_missing_and_misshaped_keys_are_listed(tmp_path: Path) -> None:
    sd = manifest_state_dict("bevcar-resnet101")
    del sd["ce_weight"]
    sd["bev_queries"] = torch.zeros(64, 200, 200)
    path = tmp_path / "bad.pth"
    torch.save({"model_state_dict": sd}, path)
    with pytest.raises(CheckpointError, match=r"1 missing \['ce_weight'\].*bev_queries: file \(64, 200, 200\)"):
        load_checkpoint(path, "bevcar-resnet101")


def test_aliased_keys_must_agree(tmp_path: Path) -> None:
    sd = manifest_state_dict("bevcar-resnet101")
    sd["shared_decoder.skip_conv1_1.0.weight"] = torch.ones_like(sd["shared_decoder.skip_conv1_1.0.weight"])
    path = tmp_path / "alias.pth"
    torch.save({"model_state_dict": sd}, path)
    with pytest.raises(CheckpointError, match="aliased keys"):
        load_checkpoint(path, "bevcar-resnet101")


def test_not_a_checkpoint(tmp_path: Path) -> None:
    path = tmp_path / "junk.pth"
    path.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="cannot read"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pth")


def test_own_checkpoint_round_trip_gives_identical_outputs(tmp_path: Path) -> None:
    torch.manual_seed(3)
    model = BEVCar(get_config("tiny")).eval()
    path = tmp_path / "tiny.pt"
    save_checkpoint(path, model, meta={"note": "test"}, step=7)
    loaded, meta = load_checkpoint(path)  # no config needed
    assert meta["note"] == "test" and meta["step"] == 7
    frame = synthetic_frame()
    assert (predict(model, [frame]) == predict(loaded, [frame])).all()
    with pytest.raises(CheckpointError, match="saved for config 'tiny'"):
        load_checkpoint(path, "bevcar-resnet101")


def test_own_checkpoint_of_another_input_size_loads_under_its_preset(tmp_path: Path) -> None:
    """``bevcar.train --image-hw`` checkpoints: the preset name loads them at the size they were
    trained at (no weight depends on it); any other difference is refused, naming the field."""
    torch.manual_seed(4)
    model = BEVCar(dataclasses.replace(get_config("tiny"), image_hw=(64, 128))).eval()
    path = tmp_path / "tiny-64.pt"
    save_checkpoint(path, model)
    loaded, _ = load_checkpoint(path, "tiny")
    assert loaded.config.image_hw == (64, 128) and loaded.config == model.config
    frame = synthetic_frame()
    assert (predict(model, [frame]) == predict(loaded, [frame])).all()
    with pytest.raises(CheckpointError, match="differ in .*use_radar"):
        load_checkpoint(path, "tiny-camera-only")


def test_dinov2_pretrained_file_loads_into_the_vit(tmp_path: Path) -> None:
    import timm

    from bevcar.network.checkpoint import load_dinov2_backbone

    vit = timm.create_model("vit_base_patch14_dinov2", pretrained=False, num_classes=0, img_size=518)
    sd = {k: torch.randn_like(v) for k, v in vit.state_dict().items()}
    sd["mask_token"] = torch.zeros(1, 768)  # present in the released file, dropped officially
    path = tmp_path / "dinov2_vitb14_pretrain.pth"
    torch.save(sd, path)
    model = BEVCar(get_config("camera-only"))
    load_dinov2_backbone(model, path)
    torch.testing.assert_close(model.encoder.blocks[11].mlp.fc2.weight, sd["blocks.11.mlp.fc2.weight"])
    torch.testing.assert_close(model.encoder.pos_embed, sd["pos_embed"])
    del sd["norm.weight"]
    torch.save(sd, path)
    with pytest.raises(CheckpointError, match="missing"):
        load_dinov2_backbone(model, path)
