"""The README's shown outputs are what their commands print today (docs/outputs.py made them)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _outputs_module():  # noqa: ANN202
    spec = importlib.util.spec_from_file_location("readme_outputs", ROOT / "docs" / "outputs.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


OUTPUTS = _outputs_module()


@pytest.fixture(scope="module")
def found() -> list:
    return [f for path in OUTPUTS.FILES for f in OUTPUTS.outputs(path)]


def test_every_producer_is_used(found: list) -> None:
    assert {name.split(":")[1] for name, *_ in found} == set(OUTPUTS.PRODUCERS)


def test_shown_outputs_are_what_the_commands_print(found: list) -> None:
    stale = [name for name, _, _, shown, produced in found if shown != produced]
    assert not stale, f"stale output blocks {stale}: run python docs/outputs.py --write"
