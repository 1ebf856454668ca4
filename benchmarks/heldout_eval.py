"""Held-out evaluation of the shipped models: networks and seeds that training never saw.

Why: the training scenarios' own evaluation seeds say little about generalisation. This script
scores both presets, for one or more sets of weights side by side (e.g. the previous and the
current shipped weights), on

* **sumo**: networks that ship inside the SUMO package (never trained on: ``bevcar.train``
  refuses them) with random traffic (20 vehicles per km of car lane at t = 0, so a city-sized
  network is as busy around the ego as a small one) and a random ego route, and
* **procedural**: generated networks with seeds >= ``scenarios.procedural.HELD_OUT_SEED_OFFSET``
  (training draws seeds below it), and
* **suburb**: two held-out networks of the ``suburb`` kind (streets with and without sidewalks),

clean and at ``night@3``, with evaluation episode seeds (>= ``EVAL_SEED_OFFSET``), so no frame
shares a seed with training. Each (weights, model, set member) is one resumable
``python -m bevcar.robustness`` run; the integer IoU counts of a set's runs are merged
(``metrics.iou.IoUAccumulator``) so a set's IoU is dataset-level over all its frames.

``python benchmarks/heldout_eval.py --weights old=runs/weights-v1,new=bevcar/weights \\
    --frames-per-net 12 --out runs/heldout`` prints the Markdown tables and writes
``heldout.json`` and ``heldout.md``; a folder of weights holds ``tiny.pt`` and
``tiny-camera-only.pt``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import sumo

from bevcontract import MAP_CLASSES, records
from metrics.iou import RING_NAMES, IoUAccumulator
from scenarios import HELD_OUT_SUMO_NETS as SUMO_NETS
from scenarios.procedural import HELD_OUT_SEED_OFFSET, procedural_names

MODELS: tuple[str, ...] = ("tiny", "tiny-camera-only")
#: Held-out generated networks: one of each kind, seeds from the held-out offset on.
#: The three suburban kinds only, so the set stays the one earlier weights were measured on (the
#: town kind came later; the SUMO-shipped cities measure what it was added for).
PROCEDURAL_HELD_OUT: tuple[str, ...] = tuple(procedural_names(range(HELD_OUT_SEED_OFFSET + 1, HELD_OUT_SEED_OFFSET + 2), kinds=("grid", "spider", "rand")))
#: Held-out suburbs (streets with and without sidewalks in one network), a set of their own so the
#: procedural set above keeps its history.
SUBURB_HELD_OUT: tuple[str, ...] = tuple(procedural_names(range(HELD_OUT_SEED_OFFSET + 1, HELD_OUT_SEED_OFFSET + 3), kinds=("suburb",)))
SETS: dict[str, tuple[str, ...]] = {"procedural": PROCEDURAL_HELD_OUT, "suburb": SUBURB_HELD_OUT}
RUNS: tuple[str, ...] = ("clean", "night@3")


def members(which: str) -> list[tuple[str, list[str]]]:
    """(member name, robustness arguments) of one evaluation set."""
    if which == "sumo":
        return [(Path(rel).name.split(".")[0] + "-" + Path(rel).parent.name, ["--net", os.path.join(sumo.SUMO_HOME, rel)]) for rel in SUMO_NETS]
    return [(which, ["--scenarios", ",".join(SETS[which])])]


def run_one(weights_dir: Path, model: str, extra: list[str], frames: int, seed: int, out: Path, threads: int) -> dict[str, list[dict[str, Any]]]:
    """One resumable robustness run (clean + night@3) of ``model`` with ``weights_dir``'s file;
    returns its per-frame IoU counts by run name."""
    ckpt = weights_dir / f"{model}.pt"
    if not ckpt.is_file():
        raise SystemExit(f"heldout_eval: {ckpt} does not exist; --weights folders must hold {', '.join(m + '.pt' for m in MODELS)}")
    summary = out / "summary.json"
    if not summary.is_file():
        cmd = [sys.executable, "-m", "bevcar.robustness", "--model", model, "--checkpoint", str(ckpt),
               "--corruption", "night", "--severity", "3", "--frames", str(frames), "--seed", str(seed),
               "--out", str(out), *extra]  # fmt: skip
        if (out / "run.json").is_file():
            cmd.append("--resume")
        env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
        print("+", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    by_run: dict[str, list[dict[str, Any]]] = {}
    for rec in records.read(out / "records.jsonl").records:  # per-frame integer counts
        if rec.get("model") == model:
            by_run.setdefault(rec["run"], []).append(rec["sums"])
    return by_run


def merged(sums: list[dict[str, Any]]) -> dict[str, Any]:
    """One IoU result (dataset-level) from per-frame integer counts of several runs, added."""
    acc = IoUAccumulator.from_result(sums[0])
    for s in sums[1:]:
        acc.merge(IoUAccumulator.from_result(s))
    return acc.result()


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


def table(rows: list[dict[str, Any]]) -> str:
    """Markdown: one row per (model, weights, run); vehicle, rings, every map class."""
    head = ["model", "weights", "run", "frames", "vehicle", *(f"veh {r}" for r in RING_NAMES), *MAP_CLASSES, "classes >= 15"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        r = row["result"]
        cls = [r["map_iou"][c] for c in MAP_CLASSES]
        n15 = sum(1 for v in cls if v is not None and v >= 15.0)
        cells = [row["model"], row["weights"], row["run"], str(r["n_frames"]), _fmt(r["vehicle_iou"]),
                 *(_fmt(r["vehicle_iou_rings"][k]) for k in RING_NAMES), *(_fmt(v) for v in cls), str(n15)]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def present(result: dict[str, Any], k: int) -> bool:
    """Whether map class ``k`` has target cells in the result's frames (TP + FN > 0)."""
    sums = result["sums"]["all"]
    return sums["map_tp"][k] + sums["map_fn"][k] > 0


def target_checks(rows: list[dict[str, Any]], weights: str) -> list[str]:
    """The generalisation targets, each with the measured numbers and met / not met."""
    res = {(r["model"], r["run"]): r["result"] for r in rows if r["weights"] == weights}
    tc, cc = res[("tiny", "clean")], res[("tiny-camera-only", "clean")]
    tn, cn = res[("tiny", "night@3")], res[("tiny-camera-only", "night@3")]
    cls = [tc["map_iou"][c] or 0.0 for c in MAP_CLASSES]
    out = [
        f"tiny clean vehicle >= 40: {tc['vehicle_iou']:.1f} -> {'met' if tc['vehicle_iou'] >= 40 else 'not met'}",
        f"tiny clean drivable >= 75: {cls[0]:.1f} -> {'met' if cls[0] >= 75 else 'not met'}",
        f"tiny clean >= 4 of 7 map classes >= 15: {sum(v >= 15 for v in cls)} -> {'met' if sum(v >= 15 for v in cls) >= 4 else 'not met'}",
    ]
    for name, r in (("tiny", tc), ("tiny-camera-only", cc)):
        rings = [r["vehicle_iou_rings"][k] for k in RING_NAMES]
        falls = all(a >= b for a, b in zip(rings, rings[1:]))
        out.append(f"{name} vehicle falls with distance: {' -> '.join(f'{v:.1f}' for v in rings)} -> {'met' if falls else 'not met'}")
    beats = [tc["vehicle_iou_rings"][k] > cc["vehicle_iou_rings"][k] for k in RING_NAMES]
    out.append(f"camera + radar beats camera-only in every ring: {'met' if all(beats) else 'not met'}")
    loss_cr, loss_co = tc["vehicle_iou"] - tn["vehicle_iou"], cc["vehicle_iou"] - cn["vehicle_iou"]
    ok = loss_co >= 2 * max(loss_cr, 0.0) and loss_co > 0
    out.append(f"night@3 vehicle loss camera-only {loss_co:.1f} vs camera + radar {loss_cr:.1f}: {'met' if ok else 'not met'} (>= 2x)")
    zeros = [f"{m}:{c}" for m, r in (("tiny", tc), ("tiny-camera-only", cc)) for k, c in enumerate(MAP_CLASSES)
             if r["map_iou"][c] == 0.0 and present(r, k)]  # fmt: skip
    if tc["vehicle_iou"] == 0.0 or cc["vehicle_iou"] == 0.0:
        zeros.append("vehicle")
    absent = [c for k, c in enumerate(MAP_CLASSES) if not present(tc, k)]
    out.append(f"classes at exactly 0 on clean frames (of those present): {', '.join(zeros) or 'none'}"
               + (f"; not in these frames' targets: {', '.join(absent)}" if absent else ""))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", default="shipped=bevcar/weights", help="LABEL=FOLDER[,LABEL=FOLDER...] of weights to compare")
    p.add_argument("--frames-per-net", type=int, default=24, help="frames per SUMO network, and per generated set (procedural, suburb)")
    p.add_argument("--seed", type=int, default=7, help="robustness --seed (episode seeds EVAL_SEED_OFFSET + seed + e)")
    p.add_argument("--sets", default="sumo,procedural,suburb")
    p.add_argument("--models", default=",".join(MODELS), help="evaluate only these presets (parallel invocations share --out)")
    p.add_argument("--only", help="run only this set member (e.g. osm-DRT, procedural) and skip the tables: for parallel invocations")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="runs/heldout")
    args = p.parse_args(argv)
    weights = [w.split("=", 1) for w in args.weights.split(",")]
    if any(len(w) != 2 for w in weights):
        p.error("--weights: write LABEL=FOLDER[,LABEL=FOLDER...], e.g. old=runs/weights-v1,new=bevcar/weights")
    sets = args.sets.split(",")
    models = args.models.split(",")
    if not set(models) <= set(MODELS):
        p.error(f"--models takes {', '.join(MODELS)}")
    if not set(sets) <= {"sumo", *SETS} or args.frames_per_net < 1:
        p.error(f"--sets takes any of sumo, {', '.join(SETS)}; --frames-per-net a positive count")
    out = Path(args.out)
    report: dict[str, Any] = {"args": vars(args), "sumo_nets": list(SUMO_NETS), **{k: list(v) for k, v in SETS.items()}, "sets": {}}
    md = []
    for which in sets:
        rows = []
        for model in models:
            for label, folder in weights:
                parts = [run_one(Path(folder), model, extra, args.frames_per_net, args.seed, out / which / label / model / name, args.threads)
                         for name, extra in members(which) if args.only in (None, name)]  # fmt: skip
                if args.only:
                    continue
                for run in RUNS:
                    rows.append({"model": model, "weights": label, "run": run, "result": merged([s for r in parts for s in r[run]])})
        if args.only:
            continue
        checks = {label: target_checks(rows, label) for label, _ in weights} if len(models) == len(MODELS) else {}
        report["sets"][which] = {"rows": rows, "targets": checks}
        where = ", ".join(SUMO_NETS if which == "sumo" else SETS[which])
        md.append(f"### {which}: {where}\n\n{table(rows)}\n")
        for label, lines in checks.items():
            md.append(f"Targets, {label} weights:\n" + "\n".join(f"- {line}" for line in lines) + "\n")
    text = "\n".join(md)
    print(text)
    out.mkdir(parents=True, exist_ok=True)
    (out / "heldout.json").write_text(json.dumps(report, indent=1, default=str))
    (out / "heldout.md").write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
