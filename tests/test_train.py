"""Training entry point: a short real run on simulated data, and resume at the same state."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from bevcar.network.checkpoint import load_checkpoint
from bevcar.predictor import predict
from bevcar.train import main
from sim.sensors.demo import demo_frame


def _state(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def test_resume_continues_at_the_same_step_with_the_same_optimizer_state(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    common = ["--config", "tiny", "--scenarios", "highway", "--grad-acc", "1", "--save-every", "1", "--threads", "2"]
    full = tmp_path / "full"
    assert main([*common, "--steps", "2", "--out", str(full)]) == 0
    part = tmp_path / "part"
    assert main([*common, "--steps", "2", "--stop-at", "1", "--out", str(part)]) == 0
    ck2 = _state(part / "latest.pt")
    assert ck2["step"] == 1 and ck2["meta"]["samples_consumed"] == 1
    assert ck2["meta"]["map_focal"] == {"alpha": [0.25] * 7, "gamma": [3.0] * 7}
    # Other focal values than the run was trained with (a recipe that changed under `sim`): refused.
    assert main([*common, "--steps", "2", "--out", str(part), "--resume", "--map-focal-gamma", "sim"]) == 2
    assert "--map-focal-gamma 3,3,3,3,3,3,3" in capsys.readouterr().err
    # A new learning rate (or step count) would be ignored by the restored schedule: refused, named.
    assert main([*common, "--steps", "2", "--out", str(part), "--resume", "--lr", "0.01"]) == 2
    err = capsys.readouterr().err
    assert "was trained with --lr" in err and "['--lr']" in err and err.count("\n") == 1
    # Resume the stopped run: it must continue at step 1 and land on the
    # same weights and optimizer state as the uninterrupted run.
    assert main([*common, "--steps", "2", "--out", str(part), "--resume"]) == 0
    a, b = _state(full / "latest.pt"), _state(part / "latest.pt")
    assert b["step"] == 2
    for k in a["model_state_dict"]:
        torch.testing.assert_close(a["model_state_dict"][k], b["model_state_dict"][k], rtol=1e-5, atol=1e-6)
    sa, sb = a["optimizer_state_dict"]["state"], b["optimizer_state_dict"]["state"]
    assert sa.keys() == sb.keys()
    assert all(int(sa[k]["step"]) == int(sb[k]["step"]) == 2 for k in sa)
    logs = [json.loads(line) for line in (part / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logs] == [1, 2]


def test_existing_run_needs_resume_and_export_ships_float16_weights(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    run = tmp_path / "run"
    args = ["--config", "tiny", "--scenarios", "highway", "--grad-acc", "1", "--steps", "1", "--threads", "2", "--out", str(run)]
    assert main(args) == 0
    assert main(args) == 2  # a second run into the same folder must not silently append
    assert "--resume" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "nothing"), "--export", str(tmp_path / "x.pt")]) == 2
    dst = tmp_path / "ship" / "tiny.pt"
    assert main(["--out", str(run), "--export", str(dst)]) == 0
    shipped = torch.load(dst, map_location="cpu", weights_only=True)
    assert "optimizer_state_dict" not in shipped
    assert all(v.dtype == torch.float16 for v in shipped["model_state_dict"].values() if v.is_floating_point())
    assert shipped["meta"]["samples_consumed"] == 1 and shipped["step"] == 1
    full, _ = load_checkpoint(run / "latest.pt")
    half, meta = load_checkpoint(dst)
    assert meta["note"].startswith("trained 1 steps")
    frame = demo_frame(seed=3)
    # float16 storage rounds weights to ~1e-3 relative: probabilities stay within a few 1e-3.
    assert np.abs(predict(full, [frame]) - predict(half, [frame])).max() < 2e-2


def test_resume_skips_whole_blocks_to_the_same_samples() -> None:
    from argparse import Namespace

    from bevcar.training import block_scenarios, training_samples

    args = Namespace(data="sim", scenarios="highway,procedural", seed=125, conditions="day:1", procedural_networks=60)
    def first_of(skip: int):  # noqa: ANN202
        stream = training_samples(args, (56, 112), 0, 1, skip=skip)
        try:
            return next(stream)[0]
        finally:
            stream.close()  # one libsumo world per process: close the episode before the next stream

    replay = training_samples(args, (56, 112), 0, 1)
    first, second = next(replay)[0], next(replay)[0]
    replay.close()
    jumped = first_of(1)
    assert jumped.frame_id == second.frame_id != first.frame_id
    assert np.array_equal(jumped.images, second.images)
    # sample 64 opens block 1: its first episode, seeded 16 above block 0's
    block1 = first_of(64).frame_id
    name = block_scenarios(("highway", "procedural"), 1, 8, 60)[0]
    assert block1.startswith(f"sim:{name}:seed{125 * 100 + 16}:")


def test_logit_offsets_move_a_well_ranked_thin_class_onto_the_threshold() -> None:
    from bevcontract import BEVTarget
    from bevcar.training import fit_logit_offsets

    rng = np.random.default_rng(0)
    z = x = 20
    targets, probs = [], []
    for _ in range(3):
        m = np.zeros((7, z, x), np.uint8)
        m[4, 5:7, :] = 1  # a 2-cell stop line, ranked right but below p = 0.4
        veh = np.zeros((z, x), np.uint8)
        veh[10:13, 10:14] = 1
        p = np.full((8, z, x), 0.05, np.float32)
        p[0] = rng.uniform(0.5, 0.9, (z, x))  # drivable everywhere: nothing to gain
        m[0] = 1
        p[4][m[4] == 1] = 0.25
        p[4][m[4] == 0] = rng.uniform(0.02, 0.12, (z, x))[m[4] == 0]
        p[7][veh == 1] = 0.45  # vehicles just under p > 0.5
        targets.append(BEVTarget(vehicle=veh, map=m, valid=np.ones((z, x), np.uint8)))
        probs.append(p)
    offsets, before, after = fit_logit_offsets(np.stack(probs), targets)
    assert before[4] == 0.0 and after[4] == 1.0 and offsets[4] > 0
    assert before[7] == 0.0 and after[7] == 1.0 and 0 < offsets[7] <= 1.0
    assert offsets[0] == 0.0 and before[0] == after[0] == 1.0
    assert offsets[1] == 0.0 and after[1] == 0.0  # a class absent from the targets is left alone
    # a class the network does not rank: flooding the grid buys no more than calling every cell positive
    probs2 = np.stack(probs).copy()
    probs2[:, 4] = rng.uniform(0.02, 0.12, probs2[:, 4].shape)
    offsets2, before2, after2 = fit_logit_offsets(probs2, targets)
    assert offsets2[4] == 0.0 and after2[4] == before2[4] == 0.0


def test_image_hw_trains_at_another_size_from_weights_of_the_preset_size(tmp_path: Path, capsys) -> None:  # noqa: ANN001
    base = ["--config", "tiny", "--scenarios", "highway", "--grad-acc", "1", "--steps", "1", "--threads", "2"]
    small = tmp_path / "small"
    assert main([*base, "--out", str(small)]) == 0  # the preset's 112 x 224
    big = tmp_path / "big"
    # Another seed: a fresh init would differ from the small run's weights everywhere.
    assert main([*base, "--seed", "7", "--image-hw", "64,128", "--init", str(small / "latest.pt"), "--out", str(big)]) == 0
    model, big_meta = load_checkpoint(big / "latest.pt")
    assert model.config.image_hw == (64, 128) and model.config.name == "tiny"
    # The run counts the samples its --init had seen, and the shipped note says so.
    assert (big_meta["samples_consumed"], big_meta["samples_total"]) == (1, 2)
    assert main(["--out", str(big), "--export", str(tmp_path / "big.pt")]) == 0
    assert load_checkpoint(tmp_path / "big.pt")[1]["note"].endswith("2 samples in all with its --init's stages")
    # The init weights were loaded: one step from the small run's weights stays within a few lr.
    a, b = _state(small / "latest.pt")["model_state_dict"], _state(big / "latest.pt")["model_state_dict"]
    params = [k for k in a if a[k].is_floating_point() and "running_" not in k]  # BN statistics follow the images
    assert max((a[k] - b[k]).abs().max().item() for k in params) < 0.01
    assert predict(model, [demo_frame(seed=3)]).shape == (1, 8, 200, 200)
    # Resuming with another size is refused, naming the size the run was trained at.
    assert main([*base, "--seed", "7", "--steps", "2", "--out", str(big), "--resume"]) == 2
    assert "--image-hw 64,128" in capsys.readouterr().err
    for bad in ("160", "100,200", "a,b"):
        assert main([*base, "--image-hw", bad, "--out", str(tmp_path / bad.replace(",", "_"))]) == 2
        assert "--image-hw" in capsys.readouterr().err
