"""Fidelity to the official BEVCar code: regenerate the golden weights and inputs from RULE.md,
load the weights through our checkpoint loader, feed the raw inputs through our pipeline and
compare every stored pipeline step, geometry array, intermediate and the logits at the
tolerances RULE.md recommends (golden_check.py lists the checks).

Fixtures: the subset shipped in ``tests/fixtures/golden`` (made by its ``make.py`` from the full
set), so the check runs from a clone; ``BEVCAR_GOLDEN_DIR=../shared/fixtures/official-golden``
runs it on the full set instead. A missing fixture fails, it never skips. The DINOv2 config is
marked slow (about 2-4 minutes on 2 cores); run it with ``pytest -m slow``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from golden_check import load_fixture, run, subsample

SHIPPED_DIR = Path(__file__).resolve().parent / "fixtures" / "golden"
FULL_DIR = Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "official-golden"
GOLDEN_DIR = Path(os.environ.get("BEVCAR_GOLDEN_DIR", SHIPPED_DIR))
CONFIGS = ("bevcar-resnet101", "camera-only", "bevcar-dinov2")
SLOW = ("bevcar-dinov2",)
#: What the repository may carry for this check (RULE: compressed, <= 15 MB).
SHIPPED_BUDGET_BYTES = 15_000_000


@pytest.mark.parametrize(
    "config", [pytest.param(c, marks=[pytest.mark.slow] if c in SLOW else []) for c in CONFIGS]
)
def test_matches_official_golden(config: str) -> None:
    npz = GOLDEN_DIR / f"{config}.npz"
    assert npz.is_file(), f"golden fixture {npz} is missing; regenerate with python tests/fixtures/golden/make.py"
    # the model protocol (the jobs' one inference path) is the same adapter code for every preset:
    # checked on the radar preset and on the slow DINOv2 one; camera-only skips its second forward
    protocol = config != "camera-only"
    reports = run(npz, protocol=protocol)
    failed = {k: v for k, v in reports.items() if not v["ok"]}
    compared = set(reports)
    assert ("protocol_probs" in compared) == protocol
    for name in ("out_logits", "weights_sha256_all", "raw_images_rule", "pipe_rgb_camXs", "pipe_velo_T_cams",
                 "geom_reference_points_cam_sub", "geom_bev_mask_any"):  # fmt: skip
        assert name in compared, name
    if config != "camera-only":
        assert {"pipe_radar_data_padded", "pipe_rad_xyz_mem", "pipe_voxel_features", "int_fuse_out"} <= compared
    assert not failed, f"golden mismatches: {failed}"


def test_shipped_fixtures_fit_the_budget_and_name_every_array() -> None:
    files = sorted(SHIPPED_DIR.glob("*.npz")) + sorted(SHIPPED_DIR.glob("*.json"))
    assert {p.stem for p in files} == set(CONFIGS)
    total = sum(p.stat().st_size for p in files)
    assert total <= SHIPPED_BUDGET_BYTES, f"{total / 1e6:.1f} MB of golden fixtures exceed the 15 MB budget"
    for config in CONFIGS:
        z, meta, manifest = load_fixture(SHIPPED_DIR / f"{config}.npz")
        assert manifest["state_dict"], config
        for name, info in meta["arrays"].items():
            assert (name in z) == info.get("shipped", True), name
            if name in z:
                kept = info.get("repo_subsample", {}).get("kept_indices_per_axis", {})
                expect = [len(kept[str(ax)]) if str(ax) in kept else n for ax, n in enumerate(info["shape"])]
                assert list(z[name].shape) == expect, name


@pytest.mark.parametrize("config", CONFIGS)
def test_shipped_subset_equals_the_full_set(config: str) -> None:
    """The shipped arrays are exact cuts of the full official files (checked where ../shared exists)."""
    full = FULL_DIR / f"{config}.npz"
    if not full.is_file():
        pytest.skip(f"full golden set not present at {FULL_DIR}; nothing to compare the shipped subset with")
    z_full = np.load(full)
    z, meta, _ = load_fixture(SHIPPED_DIR / f"{config}.npz")
    full_meta = json.loads(full.with_suffix(".json").read_text())
    assert meta["weights"]["sha256_all"] == full_meta["weights"]["sha256_all"]
    assert meta["rgb_camXs"]["sha256"] == full_meta["rgb_camXs"]["sha256"]
    for name in z_full.files:
        if name not in z:
            continue
        cut = {"repo_subsample": meta["arrays"][name].get("repo_subsample", {})}
        np.testing.assert_array_equal(subsample(z_full[name], cut), z[name], err_msg=name)
