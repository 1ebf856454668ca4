"""Training entry point: a short real run on simulated data, and resume at the same state."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from bevcar.train import main


def _state(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def test_resume_continues_at_the_same_step_with_the_same_optimizer_state(tmp_path: Path) -> None:
    common = ["--config", "tiny", "--scenarios", "highway", "--grad-acc", "1", "--save-every", "1", "--threads", "2"]
    full = tmp_path / "full"
    assert main([*common, "--steps", "2", "--out", str(full)]) == 0
    part = tmp_path / "part"
    assert main([*common, "--steps", "2", "--stop-at", "1", "--out", str(part)]) == 0
    ck2 = _state(part / "latest.pt")
    assert ck2["step"] == 1 and ck2["meta"]["samples_consumed"] == 1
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
