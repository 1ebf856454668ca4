"""Evaluate BEVCar under corruptions: ``python -m bevcar.robustness --corruption night``.

With no dataset and no download it evaluates the project's shipped model on simulator frames it
generates. Every (model, run, frame) result is appended to ``--out/records*.jsonl`` as soon as the
frame is done, as raw IoU counts; the summary is always rebuilt from those counts, so a killed run
restarted with ``--resume`` skips finished frames and ends with the same numbers.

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
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bevcar.contract import BEVTarget, SensorFrame
from metrics.iou import IoUAccumulator
from metrics.robustness import mean_relative_drop, mrr, relative_drop, mce
from reports.format import Column, Table, to_latex, to_markdown, to_text, to_csv

CLEAN = "clean"
DEFAULT_SCENARIOS = ("urban_grid", "highway", "unprotected_turn")


class UsageError(ValueError):
    """Bad command-line input; printed as one line, exit code 2."""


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
        """What must match between a run and its --resume."""
        return {
            "corruptions": self.corruptions, "severities": self.severities, "data": self.data,
            "dataroot": self.dataroot, "version": self.version, "split": self.split,
            "models": self.models, "checkpoint": self.checkpoint, "frames": self.frames,
            "seed": self.seed, "scenarios": self.scenarios,
        }  # fmt: skip


# ----------------------------------------------------------------------------- argument parsing


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m bevcar.robustness",
        description="Evaluate BEVCar clean and under corruptions; writes per-frame records and tables.",
    )
    p.add_argument("--corruption", default="night", help="NAME[,NAME...] or 'all' (python -m corruptions list)")
    p.add_argument("--severity", default="all", help="1-5, a list like 1,3,5, or 'all'")
    p.add_argument("--data", default="sim", choices=["sim", "nuscenes"])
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
    from bevcar.network.config import PRESETS
    from corruptions import CorruptionError, get_corruption, list_corruptions

    ns = build_parser().parse_args(argv)
    names = list_corruptions() if ns.corruption == "all" else [c.strip() for c in ns.corruption.split(",") if c.strip()]
    for n in names:
        try:
            get_corruption(n)
        except CorruptionError as err:
            raise UsageError(str(err)) from None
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
    if ns.data == "nuscenes" and not ns.dataroot:
        raise UsageError("--data nuscenes needs --dataroot (the folder holding the version folder, e.g. v1.0-mini)")
    if ns.data == "nuscenes" and not Path(ns.dataroot).is_dir():
        raise UsageError(f"--dataroot {ns.dataroot!r} is not a folder")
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
        out=out, resume=ns.resume, device=ns.device, shard=shard,
        scenarios=[s.strip() for s in ns.scenarios.split(",") if s.strip()], baseline=baseline,
    )  # fmt: skip
    args.runs = [RunKey(CLEAN, 0)] + [RunKey(c, s) for c in names for s in sev]
    return args


# ----------------------------------------------------------------------------- inputs


def frame_stream(args: EvalArgs, image_hw: tuple[int, int]) -> Iterator[tuple[SensorFrame, BEVTarget]]:
    """The evaluation frames, in a fixed order."""
    if args.data == "sim":
        from scenarios import ScenarioError, load_scenario
        from sim.frame_source import EVAL_SEED_OFFSET, SimStreamSpec, sim_frames

        for s in args.scenarios:
            try:
                load_scenario(s)
            except (ScenarioError, FileNotFoundError) as err:
                raise UsageError(f"--scenarios: {err}") from None
        spec = SimStreamSpec(tuple(args.scenarios), args.frames, EVAL_SEED_OFFSET + args.seed, image_hw)
        yield from sim_frames(spec)
        return
    from bevcar.data.nuscenes import NuScenesError, NuScenesFrames

    try:
        ds = NuScenesFrames(args.dataroot, args.version, args.split)
    except NuScenesError as err:
        raise UsageError(str(err)) from None
    if len(ds) == 0:
        raise UsageError(f"split {args.split!r} of {args.version} is empty")
    for i in range(min(args.frames, len(ds))):
        yield ds[i]


def load_model(name: str, args: EvalArgs, device: str):  # noqa: ANN201 (torch types stay local)
    """The model to evaluate and a line describing its weights (shipped weights by default)."""
    from bevcar.network.checkpoint import CheckpointError
    from bevcar.network.checkpoint import load_model as load

    try:
        return load(name, args.checkpoint, device, seed=args.seed)
    except CheckpointError as err:
        raise UsageError(str(err)) from None


# ----------------------------------------------------------------------------- records


def records_path(args: EvalArgs) -> Path:
    return args.out / (f"records-{args.shard[0]}-of-{args.shard[1]}.jsonl" if args.shard else "records.jsonl")


def read_records(out: Path) -> list[dict[str, Any]]:
    """Every complete record line of every records file (a torn last line is ignored)."""
    recs = []
    for path in sorted(out.glob("records*.jsonl")):
        for line in path.read_text().splitlines():
            if not line.strip():
                continue
            try:
                recs.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a line cut by a kill; its frame is simply redone
    return recs


def truncate_torn_line(path: Path) -> None:
    """Drop a partial last line left by a kill so appends start on a fresh line."""
    if not path.is_file():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        path.write_bytes(data[: data.rfind(b"\n") + 1])


# ----------------------------------------------------------------------------- evaluation


def evaluate(args: EvalArgs, log=print) -> dict[str, Any]:  # noqa: ANN001
    """Run (or resume) the evaluation and return the summary."""
    import torch
    from tqdm import tqdm

    from bevcar.predictor import batch_to_tensors
    from bevcar.data.pipeline import collate
    from corruptions import CorruptionStream, get_corruption

    run_file = args.out / "run.json"
    # Shards of one run share --out, so a shard may find its siblings' run.json and records.
    joins_existing = args.resume or args.shard is not None
    if run_file.is_file() and not joins_existing and any(args.out.glob("records*.jsonl")):
        raise UsageError(f"--out {str(args.out)!r} already holds a run; pass --resume or choose another --out")
    if joins_existing and run_file.is_file():
        old = json.loads(run_file.read_text())
        if old != args.identity():
            diff = sorted(k for k in old.keys() | args.identity().keys() if old.get(k) != args.identity().get(k))
            raise UsageError(f"this command differs from the run in {str(args.out)!r} in {diff}")
    run_file.write_text(json.dumps(args.identity(), indent=1))

    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and args.shard and "LOCAL_RANK" in os.environ:
        device = f"cuda:{os.environ['LOCAL_RANK']}"
    models = {}
    for name in args.models:
        model, line = load_model(name, args, device)
        models[name] = model
        log(line)
    hws = {m.config.image_hw for m in models.values()}
    image_hw = max(hws)  # render at the largest input size; collate resizes for the others

    done = {(r["model"], r["run"], r["frame_index"]) for r in read_records(args.out)}
    corr = {r.key: get_corruption(r.corruption) for r in args.runs if r.corruption != CLEAN}
    run_sev = {r.key: r.severity for r in args.runs if r.corruption != CLEAN}
    rec_path = records_path(args)
    truncate_torn_line(rec_path)
    # One corruption stream per run: each sees every clean frame in order (the history temporal
    # corruptions read), whether or not this shard evaluates it. Frames are shared, not copied.
    streams = {key: CorruptionStream(c, run_sev[key], seed=args.seed) for key, c in corr.items()}
    stats = {"forwards": 0, "image_encodes": 0}
    bar = tqdm(total=args.frames, desc="frames", unit="frame", file=sys.stderr, dynamic_ncols=True)
    with open(rec_path, "a") as fh:
        for index, (frame, target) in enumerate(frame_stream(args, image_hw)):
            scene = str(frame.meta.get("scene", "scene"))
            mine = args.shard is None or index % args.shard[1] == args.shard[0]
            todo = [
                (m, r) for m in args.models for r in args.runs if mine and (m, r.key, index) not in done
            ]
            lines = []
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
                    lines.append(json.dumps({
                        "model": mname, "run": run.key, "frame_index": index, "frame_id": frame.frame_id,
                        "condition": frame.condition, "sums": acc.sums(),
                    }))  # fmt: skip
            if lines:
                fh.write("\n".join(lines) + "\n")
                fh.flush()
                os.fsync(fh.fileno())
            for key, stream in streams.items():
                if key not in corrupted:
                    stream.push(frame)  # not evaluated here: still part of the history
            bar.update(1)
    bar.close()
    stats_path = args.out / "speed.json"
    stats_path.write_text(json.dumps(stats))
    return summarise(args)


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
            base = json.loads(args.baseline.read_text())
            bres = next(iter(base["results"].values()))
            bscores = {c: {s: bres[f"{c}@{s}"][metric] for s in scores[c]} for c in scores}
            block["mCE"] = mce(scores, bscores)
        out[metric] = block
    return out


# ----------------------------------------------------------------------------- output


def summary_table(summary: dict[str, Any]) -> Table:
    """One row per (model, run): vehicle IoU, rings, conditions, each map class, mIoU both ways."""
    from bevcar.contract import MAP_CLASSES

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


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = parse_args(argv)
        t0 = time.perf_counter()
        summary = evaluate(args)
    except UsageError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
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


if __name__ == "__main__":
    raise SystemExit(main())
