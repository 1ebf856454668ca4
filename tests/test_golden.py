"""Fidelity to the official BEVCar code: regenerate the golden weights from RULE.md, load them
through our checkpoint loader, feed the raw inputs through our pipeline and compare every stored
pipeline step, intermediate and the logits at the tolerances RULE.md recommends.

Fixture directory: $BEVCAR_GOLDEN_DIR (default ../shared/fixtures/official-golden). The DINOv2
configs are marked slow (about 2 minutes each on 2 cores); run them with ``pytest -m slow``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from golden_check import run

GOLDEN_DIR = Path(
    os.environ.get("BEVCAR_GOLDEN_DIR", Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "official-golden")
)
FIXTURES = sorted(GOLDEN_DIR.glob("*.npz")) if GOLDEN_DIR.is_dir() else []


def _param(path: Path):
    cfg = json.loads(path.with_suffix(".json").read_text())["configuration"]
    marks = [pytest.mark.slow] if cfg in ("bevcar-dinov2",) else []
    return pytest.param(path, id=cfg, marks=marks)


@pytest.mark.skipif(not FIXTURES, reason=f"no golden fixtures in {GOLDEN_DIR}")
@pytest.mark.parametrize("npz", [_param(p) for p in FIXTURES])
def test_matches_official_golden(npz: Path) -> None:
    reports = run(npz)
    failed = {k: v for k, v in reports.items() if not v["ok"]}
    assert "out_logits" in reports
    assert not failed, f"golden mismatches: {failed}"
