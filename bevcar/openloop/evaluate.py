"""The open-loop evaluation: load the models, then every frame through every (model, run) into
the records, and the summary rebuilt from them.

Why the loop appends one fsynced write per frame: a kill loses at most that frame, and
``--resume`` (or the merge of shards) recomputes only what is missing.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from tqdm import tqdm

from bevcontract import SensorFrame, records
from bevcontract.errors import UsageError
from bevcontract.model import ModelError
from bevcar.eval_frames import DEFAULT_RENDER_HW, eval_stream
from bevcar.models import registry
from bevcar.models.registry import CheckedModel
from bevcar.openloop.config import CLEAN, PROG, EvalArgs, run_provenance
from bevcar.openloop.folder import check_out_writable, check_run_folder, read_records, records_path, run_locks, write_json_atomic
from bevcar.openloop.summary import summarise
from corruptions import CorruptionStream, get_corruption
from metrics.iou import IoUAccumulator


def check_device(name: str) -> str:
    """bevcar.device.resolve_device, imported on use: torch costs ~1.5 s that --help need not pay."""
    from bevcar.device import resolve_device  # noqa: PLC0415

    return resolve_device(name)


def load_baseline(args: EvalArgs) -> dict[str, Any] | None:
    """The baseline's results for this run's corruption runs (first model of its summary)."""
    if args.baseline is None:
        return None
    try:
        base = json.loads(args.baseline.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise UsageError(f"--baseline {str(args.baseline)!r} is not JSON; pass the summary.json of a baseline run") from None
    results = base.get("results") if isinstance(base, dict) else None
    if not isinstance(results, dict) or not results or not isinstance(next(iter(results.values())), dict):
        raise UsageError(f"--baseline {str(args.baseline)!r} has no results; pass the summary.json of a {PROG} run")
    model, bres = next(iter(results.items()))
    missing = [r.key for r in args.runs if r.corruption != CLEAN and r.key not in bres]
    if missing:
        raise UsageError(
            f"--baseline {str(args.baseline)!r} ({model}) lacks {missing[:6]}{' ...' if len(missing) > 6 else ''}; "
            "pass the summary of a run with the same corruptions and severities"
        )
    return bres



def prepare(args: EvalArgs, log: Callable[[str], None] = print) -> None:
    """Load the models and the baseline and check the run folder: every check before a write.

    The cheap file checks come first, so a bad --baseline or --out is refused before a model is
    loaded; the weights' provenance lines are printed once everything passed."""
    args.device = _device(args)
    args.baseline_results = load_baseline(args)
    check_run_folder(args, compare=False)
    if args.out.is_dir():  # a run in progress there is refused now, not after the models loaded
        with run_locks(args):
            pass
    for spec in args.models:
        model = registry.load(spec, args.model_args, device=args.device, checkpoint=args.checkpoint, seed=args.seed)
        if model.name in args.loaded:
            raise UsageError(
                f"--model {spec!r} is named {model.name!r}, as {args.loaded[model.name].spec!r} is; "
                "records and tables key on the name: give the models distinct names"
            )
        args.loaded[model.name] = model
        args.provenance[model.name] = model.provenance
    check_run_folder(args)
    check_out_writable(args.out)
    for model in args.loaded.values():
        log(model.weights_line)



def _device(args: EvalArgs) -> str:
    device = check_device(args.device)
    if device.startswith("cuda") and args.shard and "LOCAL_RANK" in os.environ:
        device = f"cuda:{os.environ['LOCAL_RANK']}"
    return device



def evaluate(args: EvalArgs, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Run (or resume) the evaluation of a prepared run and return the summary."""
    with run_locks(args):
        check_run_folder(args)  # again, now that no other process can write here
        write_json_atomic(args.out / "run.json", {**args.identity(), "provenance": run_provenance(args)})
        try:
            _evaluate_locked(args, log)
        except ModelError as err:  # a model that fails mid-run (a worker that died, hung, a bad output)
            kept = len({(r["model"], r["run"], r["frame_index"]) for r in read_records(args.out)})
            if not kept:
                raise
            raise ModelError(f"{err}; the {kept} finished records are kept: rerun with --resume to go on") from err
    return summarise(args)



def render_hw(models: Sequence[CheckedModel]) -> tuple[int, int]:
    """The camera size frames are rendered at: the largest any model needs (each model's frames are
    resized to its own size), or the simulator's default when none names one."""
    sizes = [tuple(m.needs.image_hw) for m in models if m.needs.image_hw is not None]
    return max(sizes) if sizes else DEFAULT_RENDER_HW  # type: ignore[return-value]


def _evaluate_locked(args: EvalArgs, log: Callable[[str], None]) -> None:
    models = args.loaded
    image_hw = render_hw(list(models.values()))

    rec_path = records_path(args)
    cut = records.repair(rec_path)  # a kill mid-write: that frame is not done and is redone
    if cut:
        log(f"{rec_path.name}: cut a torn last line ({cut} bytes) left by a kill; its frame is computed again")
    done = {(r["model"], r["run"], r["frame_index"]) for r in read_records(args.out)}
    if len(done) >= args.frames * len(models) * len(args.runs):
        return  # e.g. the merge after --jobs or shards: nothing to compute, no frame to render
    corr = {r.key: get_corruption(r.corruption) for r in args.runs if r.corruption != CLEAN}
    run_sev = {r.key: r.severity for r in args.runs if r.corruption != CLEAN}
    # One corruption stream per run: each sees every clean frame in order (the history temporal
    # corruptions read), whether or not this shard evaluates it. Frames are shared, not copied.
    streams = {key: CorruptionStream(c, run_sev[key], seed=args.seed) for key, c in corr.items()}
    # closed on an error too, so the one-line error message starts a line of its own
    with tqdm(total=args.frames, desc="frames", unit="frame", file=sys.stderr, dynamic_ncols=True) as bar:
        history = any(c.needs_history for c in corr.values())
        index = -1
        for frame, target, evaluated in eval_stream(args.source, image_hw, history=history):
            if not evaluated:  # an earlier keyframe of the scene: history of the temporal corruptions
                for stream in streams.values():
                    stream.push(frame)
                continue
            index += 1
            where = _where(frame)
            mine = args.shard is None or index % args.shard[1] == args.shard[0]
            recs: list[dict[str, Any]] = []
            corrupted: dict[str, SensorFrame] = {}
            for name, model in models.items():
                for run in args.runs:
                    if not mine or (name, run.key, index) in done:
                        continue
                    if run.corruption == CLEAN:
                        f = frame
                    else:
                        if run.key not in corrupted:  # once per frame, shared by all models
                            corrupted[run.key] = streams[run.key](frame)
                        f = corrupted[run.key]
                    # One inference path for every model; a BEVCar preset reuses the clean image
                    # encoding itself when a radar-only corruption leaves the images untouched.
                    probs = model.predict([f])[0]
                    acc = IoUAccumulator()
                    acc.update(probs, target, frame.condition, scene=where["scene"])
                    recs.append({
                        "model": name, "run": run.key, "frame_index": index, "frame_id": frame.frame_id,
                        "condition": frame.condition, **where, "sums": acc.sums(),
                    })  # fmt: skip
            records.append(rec_path, recs)  # one fsynced write per frame: a kill loses at most this frame
            for key, stream in streams.items():
                if key not in corrupted:
                    stream.push(frame)  # not evaluated here: still part of the history
            bar.update(1)
    stats = {k: sum((m.stats or {}).get(k, 0) for m in models.values()) for k in ("forwards", "image_encodes", "reused_outputs")}
    if stats["forwards"] or not args.shard:  # counts of this process (a merge that computes nothing keeps the shards')
        name = f"speed-{args.shard[0]}-of-{args.shard[1]}.json" if args.shard else "speed.json"
        (args.out / name).write_text(json.dumps(stats))


def _where(frame: SensorFrame) -> dict[str, Any]:
    """Where a frame comes from: scene, and for simulated frames scenario and episode seed."""
    meta = frame.meta
    out: dict[str, Any] = {"scene": str(meta.get("scene", meta.get("scene_name", "scene")))}
    if "scenario" in meta:
        out["scenario"] = str(meta["scenario"])
    if "episode_seed" in meta:
        out["episode_seed"] = int(meta["episode_seed"])
    return out

