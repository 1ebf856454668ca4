"""Evaluate BEVCar under corruptions: ``python -m bevcar.robustness --corruption night``.

With no dataset and no download it evaluates the project's shipped model on simulator frames it
generates. Every (model, run, frame) result is appended to ``--out/records*.jsonl`` as soon as the
frame is done, as raw IoU counts; the summary is always rebuilt from those counts, so a killed run
restarted with ``--resume`` skips finished frames and ends with the same numbers. Records follow
:mod:`bevcar.contract.records`: a last line without its newline was cut by a kill, so its frame
is not counted as done; ``--resume`` cuts it and computes that frame again.

Scale-out: ``--shard K/N`` evaluates frames K, K+N, ... into its own records file; under torchrun
(``torchrun --nproc-per-node G -m bevcar.robustness ...``) the shard is taken from RANK and
WORLD_SIZE and each rank uses its own GPU. When all shards are done, run the same command once
more with ``--resume`` (no shard) to merge them into the summary.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from bevcar.contract import MAP_CLASSES, SensorFrame, records
from bevcar.contract.errors import FileFormatError, UsageError, run_cli
from bevcar.data.nuscenes import check_dataroot
from bevcar.data.pipeline import collate
from bevcar.frames import DATA_SOURCES, DEFAULT_SCENARIOS, EvalFrames, eval_frames
from bevcar.network.checkpoint import load_model
from bevcar.network.config import PRESETS
from bevcar.predictor import batch_to_tensors
from corruptions import CorruptionError, CorruptionStream, get_corruption, list_corruptions
from metrics.iou import IoUAccumulator
from metrics.robustness import mce, mean_relative_drop, mrr, relative_drop
from reports.format import Column, Table, to_csv, to_latex, to_markdown, to_text
from scenarios import ScenarioError, load_scenario

PROG = "python -m bevcar.robustness"
CLEAN = "clean"


@dataclass(frozen=True)
class RunKey:
    """One evaluation condition: clean, or a corruption at a severity."""

    corruption: str
    severity: int

    @property
    def key(self) -> str:
        return CLEAN if self.corruption == CLEAN else f"{self.corruption}@{self.severity}"


@dataclass
class EvalArgs:
    """The parsed command line (validated)."""

    corruptions: list[str]
    severities: list[int]
    data: str
    dataroot: str | None
    version: str
    split: str
    models: list[str]
    checkpoint: str | None
    frames: int
    seed: int
    out: Path
    resume: bool
    device: str
    shard: tuple[int, int] | None
    scenarios: list[str]
    baseline: Path | None
    runs: list[RunKey] = field(default_factory=list)

    def identity(self) -> dict[str, Any]:
        """What must match between a run and its --resume (written to ``run.json``)."""
        return {
            "corruptions": self.corruptions, "severities": self.severities, "data": self.data,
            "dataroot": self.dataroot, "version": self.version, "split": self.split,
            "models": self.models, "checkpoint": self.checkpoint, "frames": self.frames,
            "seed": self.seed, "scenarios": self.scenarios,
        }  # fmt: skip

    @property
    def source(self) -> EvalFrames:
        """The frames this run evaluates (the report rebuilds them from ``run.json`` the same way)."""
        return EvalFrames.from_run_args(self.identity())


# ----------------------------------------------------------------------------- argument parsing


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Evaluate BEVCar clean and under corruptions; writes per-frame records and tables.",
    )
    p.add_argument("--corruption", default="night", help="NAME[,NAME...] or 'all' (python -m corruptions list)")
    p.add_argument("--severity", default="all", help="1-5, a list like 1,3,5, or 'all'")
    p.add_argument("--data", default="sim", choices=list(DATA_SOURCES))
    p.add_argument("--dataroot", help="nuScenes root folder (with --data nuscenes)")
    p.add_argument("--version", default="v1.0-trainval", help="nuScenes version, e.g. v1.0-mini")
    p.add_argument("--split", default="drn", help="nuScenes split: train, val, mini_val, drn (day/rain/night val)")
    p.add_argument("--model", default="tiny", help="config name(s), comma separated (bevcar.network.config.PRESETS)")
    p.add_argument("--checkpoint", help="weights file (released BEVCar .pth or this project's .pt)")
    p.add_argument("--frames", type=int, default=8, help="frames to evaluate (sim: generated; nuScenes: first N)")
    p.add_argument("--seed", type=int, default=0, help="seed of the corruptions and of the simulated scenes")
    p.add_argument("--out", default="runs/robustness", help="output folder")
    p.add_argument("--resume", action="store_true", help="continue a killed run in --out")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    p.add_argument("--shard", help="K/N: evaluate only frames K, K+N, ... (merge with --resume)")
    p.add_argument("--scenarios", default=",".join(DEFAULT_SCENARIOS), help="sim scenarios (with --data sim)")
    p.add_argument("--baseline", help="summary.json of a baseline run, for mCE")
    return p


def parse_args(argv: Sequence[str] | None) -> EvalArgs:
    """The validated command line; bad input raises a BoundaryError that names the option."""
    ns = build_parser().parse_args(argv)
    names = list_corruptions() if ns.corruption == "all" else [c.strip() for c in ns.corruption.split(",") if c.strip()]
    for n in names:
        try:
            get_corruption(n)
        except CorruptionError as err:
            raise UsageError(f"--corruption: {err}") from None
    if ns.severity == "all":
        sev = [1, 2, 3, 4, 5]
    else:
        try:
            sev = sorted({int(s) for s in ns.severity.replace("-", ",").split(",")})
            if "-" in ns.severity:
                lo, hi = (int(s) for s in ns.severity.split("-"))
                sev = list(range(lo, hi + 1))
        except ValueError:
            raise UsageError(f"--severity {ns.severity!r}: use 1-5, a list like 1,3,5, or 'all'") from None
    if not sev or any(s < 1 or s > 5 for s in sev):
        raise UsageError(f"--severity {ns.severity!r}: severities run from 1 to 5")
    models = [m.strip() for m in ns.model.split(",") if m.strip()]
    for m in models:
        if m not in PRESETS:
            raise UsageError(f"--model {m!r} is unknown; choose from {sorted(PRESETS)}")
    if ns.checkpoint and len(models) != 1:
        raise UsageError("--checkpoint needs exactly one --model")
    if ns.checkpoint and not Path(ns.checkpoint).is_file():
        raise UsageError(f"--checkpoint {ns.checkpoint!r} does not exist")
    if ns.frames <= 0:
        raise UsageError("--frames must be positive")
    scenarios = [s.strip() for s in ns.scenarios.split(",") if s.strip()]
    if ns.data == "nuscenes":
        if not ns.dataroot:
            raise UsageError("--data nuscenes needs --dataroot (the folder holding the version folder, e.g. v1.0-mini)")
        check_dataroot(ns.dataroot, ns.version)  # a FileFormatError naming the folder and the fix
    else:
        if not scenarios:
            raise UsageError("--scenarios is empty; give names like highway,urban_grid")
        for s in scenarios:
            try:
                load_scenario(s)
            except ScenarioError as err:
                raise UsageError(f"--scenarios: {err}") from None
    shard = None
    if ns.shard:
        try:
            k, n = (int(v) for v in ns.shard.split("/"))
        except ValueError:
            raise UsageError(f"--shard {ns.shard!r}: use K/N, e.g. 0/2") from None
        if not (0 <= k < n):
            raise UsageError(f"--shard {ns.shard!r}: need 0 <= K < N")
        shard = (k, n)
    elif int(os.environ.get("WORLD_SIZE", "1")) > 1:
        shard = (int(os.environ.get("RANK", "0")), int(os.environ["WORLD_SIZE"]))
    out = Path(ns.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise UsageError(f"--out {str(out)!r} is not writable ({err.strerror})") from None
    baseline = Path(ns.baseline) if ns.baseline else None
    if baseline is not None and not baseline.is_file():
        raise UsageError(f"--baseline {ns.baseline!r} does not exist (pass a run's summary.json)")
    args = EvalArgs(
        corruptions=names, severities=sev, data=ns.data, dataroot=ns.dataroot, version=ns.version,
        split=ns.split, models=models, checkpoint=ns.checkpoint, frames=ns.frames, seed=ns.seed,
        out=out, resume=ns.resume, device=ns.device, shard=shard, scenarios=scenarios, baseline=baseline,
    )  # fmt: skip
    args.runs = [RunKey(CLEAN, 0)] + [RunKey(c, s) for c in names for s in sev]
    return args


# ----------------------------------------------------------------------------- records


def records_path(args: EvalArgs) -> Path:
    """This process's records file: one per shard, so shards never append to the same file."""
    return args.out / (f"records-{args.shard[0]}-of-{args.shard[1]}.jsonl" if args.shard else "records.jsonl")


def read_records(out: Path) -> list[dict[str, Any]]:
    """The complete records of every records file of ``out`` (torn last lines do not count)."""
    return [r for f in records.read_all(sorted(out.glob("records*.jsonl"))) for r in f.records]


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise FileFormatError(f"{path} is not valid JSON ({what}); restore it or choose another --out") from None


# ----------------------------------------------------------------------------- evaluation


def _check_run_folder(args: EvalArgs) -> None:
    """Refuse to mix a new run into an old one; write ``run.json``."""
    run_file = args.out / "run.json"
    # Shards of one run share --out, so a shard may find its siblings' run.json and records.
    joins_existing = args.resume or args.shard is not None
    if run_file.is_file() and not joins_existing and any(args.out.glob("records*.jsonl")):
        raise UsageError(f"--out {str(args.out)!r} already holds a run; pass --resume or choose another --out")
    if joins_existing and run_file.is_file():
        old = _read_json(run_file, "the run's arguments")
        if old != args.identity():
            diff = sorted(k for k in old.keys() | args.identity().keys() if old.get(k) != args.identity().get(k))
            raise UsageError(f"this command differs from the run in {str(args.out)!r} in {diff}")
    run_file.write_text(json.dumps(args.identity(), indent=1))


def _device(args: EvalArgs) -> str:
    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and args.shard and "LOCAL_RANK" in os.environ:
        device = f"cuda:{os.environ['LOCAL_RANK']}"
    return device


def evaluate(args: EvalArgs, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run (or resume) the evaluation and return the summary."""
    lock_name = f".lock-{args.shard[0]}-of-{args.shard[1]}" if args.shard else ".lock"
    with records.RunLock(args.out, lock_name):
        _check_run_folder(args)
        _evaluate_locked(args, log)
    return summarise(args)


def _evaluate_locked(args: EvalArgs, log: Callable[[str], None]) -> None:
    device = _device(args)
    models = {}
    for name in args.models:
        model, line = load_model(name, args.checkpoint, device, seed=args.seed)
        models[name] = model
        log(line)
    image_hw = max(m.config.image_hw for m in models.values())  # collate resizes for the others

    rec_path = records_path(args)
    cut = records.repair(rec_path)  # a kill mid-write: that frame is not done and is redone
    if cut:
        log(f"{rec_path.name}: cut a torn last line ({cut} bytes) left by a kill; its frame is computed again")
    done = {(r["model"], r["run"], r["frame_index"]) for r in read_records(args.out)}
    corr = {r.key: get_corruption(r.corruption) for r in args.runs if r.corruption != CLEAN}
    run_sev = {r.key: r.severity for r in args.runs if r.corruption != CLEAN}
    # One corruption stream per run: each sees every clean frame in order (the history temporal
    # corruptions read), whether or not this shard evaluates it. Frames are shared, not copied.
    streams = {key: CorruptionStream(c, run_sev[key], seed=args.seed) for key, c in corr.items()}
    stats = {"forwards": 0, "image_encodes": 0}
    bar = tqdm(total=args.frames, desc="frames", unit="frame", file=sys.stderr, dynamic_ncols=True)
    for index, (frame, target) in enumerate(eval_frames(args.source, image_hw)):
        scene = str(frame.meta.get("scene", "scene"))
        mine = args.shard is None or index % args.shard[1] == args.shard[0]
        todo = [(m, r) for m in args.models for r in args.runs if mine and (m, r.key, index) not in done]
        recs: list[dict[str, Any]] = []
        corrupted: dict[str, SensorFrame] = {}
        for mname in args.models:
            model = models[mname]
            runs = [r for (m, r) in todo if m == mname]
            if not runs:
                continue
            clean_feats = None
            for run in runs:
                if run.corruption == CLEAN:
                    f = frame
                else:
                    if run.key not in corrupted:  # once per frame, shared by all models
                        corrupted[run.key] = streams[run.key](frame)
                    f = corrupted[run.key]
                # Radar-only corruptions leave images and calibration untouched (checked, not assumed).
                radar_only = (
                    run.corruption != CLEAN
                    and corr[run.key].group == "radar"
                    and f.images is frame.images
                    and np.array_equal(f.ego_T_cam, frame.ego_T_cam)
                )
                batch = collate([f], model.config.image_hw, model.grid, radar=model.config.use_radar)
                rgb, pix, cam0, radar = batch_to_tensors(batch, device)
                with torch.no_grad():
                    if radar_only or run.corruption == CLEAN:
                        # The image branch depends only on the (clean) images: compute it once
                        # per frame and reuse it for every radar-only corruption.
                        if clean_feats is None:
                            clean_feats = model.encode_images(rgb)
                            stats["image_encodes"] += 1
                        model.check_inputs(rgb, pix, cam0, radar)
                        logits = model.forward_from_features(clean_feats, pix, cam0, radar)
                    else:
                        logits = model(rgb, pix, cam0, radar)
                        stats["image_encodes"] += 1
                stats["forwards"] += 1
                probs = torch.sigmoid(logits)[0].cpu().numpy()
                acc = IoUAccumulator(model.output_grid)
                acc.update(probs, target, frame.condition, scene=scene)
                recs.append({
                    "model": mname, "run": run.key, "frame_index": index, "frame_id": frame.frame_id,
                    "condition": frame.condition, "sums": acc.sums(),
                })  # fmt: skip
        records.append(rec_path, recs)  # one fsynced write per frame: a kill loses at most this frame
        for key, stream in streams.items():
            if key not in corrupted:
                stream.push(frame)  # not evaluated here: still part of the history
        bar.update(1)
    bar.close()
    (args.out / "speed.json").write_text(json.dumps(stats))


def summarise(args: EvalArgs) -> dict[str, Any]:
    """Merge all records into per-(model, run) results and robustness figures."""
    groups: dict[tuple[str, str], dict[int, dict[str, Any]]] = defaultdict(dict)
    for r in read_records(args.out):
        groups[(r["model"], r["run"])][r["frame_index"]] = r
    results: dict[str, dict[str, Any]] = {}
    complete = True
    for m in args.models:
        results[m] = {}
        for run in args.runs:
            recs = groups.get((m, run.key), {})
            if len(recs) < args.frames:
                complete = False
            acc = None
            for idx in sorted(recs):
                part = IoUAccumulator.from_result({"sums": recs[idx]["sums"]})
                acc = part if acc is None else acc.merge(part)
            if acc is not None:
                res = acc.result()
                res.pop("sums", None)
                res["n_frames"] = acc.n_frames
                results[m][run.key] = res
    summary: dict[str, Any] = {"args": args.identity(), "complete": complete, "results": results}
    summary["robustness"] = {m: robustness_block(results[m], args) for m in args.models}
    return summary


def robustness_block(res: dict[str, Any], args: EvalArgs) -> dict[str, Any]:
    """Relative drop, RR / mRR (and mCE against --baseline) for vehicle IoU and map mIoU."""
    if CLEAN not in res:
        return {}
    out: dict[str, Any] = {}
    for metric in ("vehicle_iou", "map_miou"):
        scores = {
            c: {s: res[f"{c}@{s}"][metric] for s in args.severities if f"{c}@{s}" in res}
            for c in args.corruptions
        }
        scores = {c: v for c, v in scores.items() if v}
        clean = res[CLEAN][metric]
        if not scores or not clean:
            continue
        block: dict[str, Any] = {
            "clean": clean,
            "relative_drop": relative_drop(scores, clean),
            "mean_relative_drop": mean_relative_drop(scores, clean),
            "mRR": mrr(scores, clean),
        }
        if args.baseline is not None:
            base = _read_json(args.baseline, "--baseline summary")
            try:
                bres = next(iter(base["results"].values()))
                bscores = {c: {s: bres[f"{c}@{s}"][metric] for s in scores[c]} for c in scores}
            except (KeyError, TypeError, StopIteration, AttributeError) as err:
                raise FileFormatError(
                    f"--baseline {args.baseline}: lacks results for {err} (pass the summary.json of a "
                    "run with the same corruptions and severities)"
                ) from None
            block["mCE"] = mce(scores, bscores)
        out[metric] = block
    return out


# ----------------------------------------------------------------------------- output


def summary_table(summary: dict[str, Any]) -> Table:
    """One row per (model, run): vehicle IoU, rings, conditions, each map class, mIoU both ways."""
    rows = []
    for m, runs in summary["results"].items():
        for key, r in runs.items():
            row: dict[str, Any] = {"model": m, "run": key, "frames": r["n_frames"], "vehicle": r["vehicle_iou"]}
            for ring, v in r["vehicle_iou_rings"].items():
                row[f"veh {ring}"] = v
            for cond in ("day", "rain", "night"):
                c = r["conditions"].get(cond)
                row[f"veh {cond}"] = None if c is None else c["vehicle_iou"]
            for cls, v in zip(MAP_CLASSES, r["map_iou"].values() if isinstance(r["map_iou"], dict) else r["map_iou"]):
                row[cls] = v
            row["map mIoU"] = r["map_miou"]
            row["map mIoU (official)"] = r["map_miou_official"]
            rows.append(row)
    cols = list(rows[0].keys()) if rows else []
    return Table(
        columns=[Column(c, decimals=(0 if c == "frames" else 1)) for c in cols],
        rows=rows,
        caption="BEV IoU (%) clean and under corruptions. map mIoU: mean over all 7 classes; "
        "(official): mean over classes with non-zero IoU, as the official eval.py.",
        label="tab:robustness",
    )


def write_outputs(summary: dict[str, Any], out: Path) -> Table:
    table = summary_table(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
    (out / "summary.md").write_text(to_markdown(table))
    (out / "summary.csv").write_text(to_csv(table))
    (out / "summary.tex").write_text(to_latex(table))
    return table


def _run(argv: Sequence[str] | None) -> int:
    t0 = time.perf_counter()
    args = parse_args(argv)
    summary = evaluate(args)
    table = write_outputs(summary, args.out)
    print(to_text(table))
    for m, block in summary["robustness"].items():
        for metric, b in block.items():
            drops = ", ".join(f"{c} {v:.1f}%" for c, v in b["mean_relative_drop"].items())
            line = f"{m} {metric}: clean {b['clean']:.1f}, mRR {b['mRR']:.1f}; mean relative drop: {drops}"
            if "mCE" in b:
                line += f", mCE {b['mCE']:.1f}"
            print(line)
    if not summary["complete"]:
        print("note: some frames are missing (other shards?); run again with --resume to complete the summary")
    print(f"wrote {args.out}/summary.{{json,md,csv,tex}} and per-frame records in {time.perf_counter() - t0:.0f} s")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; bad input prints one ``error:`` line and exits 2."""
    return run_cli(PROG, lambda: _run(argv))


if __name__ == "__main__":
    raise SystemExit(main())
