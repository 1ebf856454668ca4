"""``python -m bevcar.models list`` / ``check MODEL``: the models every job can evaluate.

``list`` shows the BEVCar presets and the installed plug-ins (entry points of the group
``bevcar.models``) with their declared channels and needs; a plug-in that cannot be built with
its default arguments is listed with the one-line reason. ``check MODEL [--model-arg K=V]``
builds a model and runs it on one simulated frame, checking the output contract, so a plug-in's
author sees every protocol problem before a long run.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import numpy as np

from bevcontract import OUTPUT_CHANNELS
from bevcontract.errors import BoundaryError, run_cli
from bevcar.eval_frames import DEFAULT_RENDER_HW, EvalFrames, eval_frames
from bevcar.models import registry
from bevcar.network.config import PRESETS
from reports.format import Column, Table, to_text

PROG = "python -m bevcar.models"


def _channels_text(channels: Sequence[str]) -> str:
    return "all 8" if tuple(channels) == OUTPUT_CHANNELS else ",".join(channels)


def _list() -> int:
    rows = []
    for name, cfg in sorted(PRESETS.items()):
        rows.append({
            "model": name, "kind": "preset", "from": "bevcar.network.config", "channels": "all 8",
            "radar": "yes" if cfg.use_radar else "no", "image": f"{cfg.image_hw[0]}x{cfg.image_hw[1]}",
        })  # fmt: skip
    for name, target in sorted(registry.entry_points().items()):
        row = {"model": name, "kind": "plug-in", "from": target}
        try:
            m = registry.load(name)
        except BoundaryError as err:
            row["channels"] = f"cannot build with default arguments: {err}"
        else:
            row.update({
                "channels": _channels_text(m.channels), "radar": "yes" if m.needs.radar else "no",
                "image": "any" if m.needs.image_hw is None else f"{m.needs.image_hw[0]}x{m.needs.image_hw[1]}",
            })  # fmt: skip
            m.close()
        rows.append(row)
    cols = [Column(k) for k in ("model", "kind", "from", "channels", "radar", "image")]
    print(to_text(Table(columns=cols, rows=rows, caption="Models: presets and installed plug-ins (entry-point group "
                        f"'{registry.ENTRY_POINT_GROUP}'). Any MODULE:FACTORY or PATH.py:FACTORY works too.")))
    return 0


def _check(ns: argparse.Namespace) -> int:
    registry.check_spec(ns.model)
    args = registry.parse_model_args(ns.model_arg, ns.model_args)
    model = registry.load(ns.model, args)
    hw = tuple(model.needs.image_hw) if model.needs.image_hw else DEFAULT_RENDER_HW
    source = EvalFrames(data="sim", frames=1, seed=0, scenarios=("urban_grid",), conditions=("day",))
    frame, _ = next(iter(eval_frames(source, hw)))  # type: ignore[arg-type]
    probs = model.predict([frame])
    model.close()
    print(registry.provenance_line(model.provenance))
    values = probs[0][~np.isnan(probs[0])]  # NaN: channels not predicted
    print(
        f"ok: {model.name} predicts {_channels_text(model.channels)} -> (1, 8, {probs.shape[2]}, {probs.shape[3]}) "
        f"float32 in [{float(values.min()):.3f}, {float(values.max()):.3f}] on {frame.frame_id}"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="The BEV models the testbed can evaluate.")
    sub = p.add_subparsers(dest="cmd", required=True)
    sub.add_parser("list", help="presets and installed plug-ins with their channels")
    c = sub.add_parser("check", help="build a model and check its output contract on one simulated frame")
    c.add_argument("model", help="a preset, plug-in name, MODULE:FACTORY or PATH.py:FACTORY[@PYTHON]")
    c.add_argument("--model-arg", action="append", metavar="KEY=VALUE", help="factory argument (repeatable)")
    c.add_argument("--model-args", metavar="FILE.yaml", help="factory arguments from a YAML mapping")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    def body() -> int:
        ns = build_parser().parse_args(argv)
        return _list() if ns.cmd == "list" else _check(ns)

    return run_cli(PROG, body)


if __name__ == "__main__":
    sys.exit(main())
