"""The training loop of ``python -m bevcar.train`` and what it needs (checks, data, export).

A library module: the job (``bevcar.train``) holds the command line and imports this only after
its arguments parsed, so ``--help`` does not pay for torch and the nuScenes devkit. The recipe
is described in the job's docstring.
"""


from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import os
import random
import sys
import time
from collections.abc import Iterator, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from bevcontract import MAP_CLASSES, OUTPUT_CHANNELS, VEHICLE_CHANNEL, BEVTarget, SensorFrame, records
from bevcontract.errors import CheckpointError, UsageError, check_out_folder
from bevcar.data.nuscenes import NuScenesFrames, check_dataroot
from bevcar.data.pipeline import collate, collate_targets
from bevcar.device import resolve_device
from bevcar.network.checkpoint import load_checkpoint, save_checkpoint, shipped_weights
from bevcar.network.config import BEVCarConfig, get_config
from bevcar.network.losses import FOCAL_ALPHA, FOCAL_GAMMA, SIM_MAP_ALPHA, SIM_MAP_GAMMA, bevcar_loss
from bevcar.network.model import BEVCar
from bevcar.predictor import batch_to_tensors, predict
from metrics.iou import MAP_THRESHOLD, VEHICLE_THRESHOLD
from scenarios import load_scenario
from scenarios.build import sumo_home
from scenarios.procedural import HELD_OUT_SEED_OFFSET, KINDS, TOKEN_KINDS, procedural_name
from sim.frame_source import EVAL_SEED_OFFSET, TRAIN_CONDITIONS, SimStreamSpec, sim_frames


PROCEDURAL = "procedural"


def check_args(args: argparse.Namespace) -> None:
    """Refuse bad arguments with one line naming the option, before a model is built or --out is
    touched (a bad value must never train for minutes first)."""
    if math.isnan(args.lr) or args.lr <= 0:
        raise UsageError(f"--lr must be a positive number, got {args.lr}")
    if math.isnan(args.weight_decay) or args.weight_decay < 0:
        raise UsageError(f"--weight-decay must be >= 0, got {args.weight_decay}")
    if math.isnan(args.vehicle_pos_weight) or args.vehicle_pos_weight <= 0:
        raise UsageError(f"--vehicle-pos-weight must be > 0, got {args.vehicle_pos_weight}")
    for opt, value, low in (
        ("--steps", args.steps, 1), ("--batch-size", args.batch_size, 1), ("--grad-acc", args.grad_acc, 1),
        ("--save-every", args.save_every, 1), ("--stop-at", args.stop_at, 0), ("--threads", args.threads, 0),
        ("--seed", args.seed, 0), ("--calibrate", args.calibrate, 0),
    ):  # fmt: skip
        if value < low:
            raise UsageError(f"{opt} must be >= {low}, got {value}")
    resolve_device(args.device)
    check_launch(os.environ)
    out = check_out_folder(args.out)
    if args.export:
        return  # --export reads --out's checkpoint (export_shipped names a missing one)
    if args.resume and not ((out / "latest.pt").is_file() or (out / "log.jsonl").is_file()):
        raise UsageError(f"--resume: {str(out)!r} holds no training run (no latest.pt, no log.jsonl); drop --resume to start one")
    if not args.resume and ((out / "latest.pt").exists() or (out / "log.jsonl").exists()):
        raise UsageError(f"{out} already holds a training run; pass --resume to continue it or choose a new --out")
    parse_map_alpha(args.map_focal_alpha)
    if args.image_hw:
        parse_image_hw(args.image_hw)
    parse_map_gamma(args.map_focal_gamma)
    if args.init:
        path = init_path(args.init)
        if not path.is_file():
            raise CheckpointError(f"--init {args.init!r} is neither a checkpoint file nor a preset with shipped weights")
        with open(path, "rb") as fh:
            head = fh.read(4)
        if head[:1] != b"\x80" and head != b"PK\x03\x04":
            raise CheckpointError(f"--init {args.init!r} is not a PyTorch checkpoint (.pt/.pth written by torch.save)")
    if args.data == "nuscenes":
        if not args.dataroot:
            raise UsageError("--data nuscenes needs --dataroot (the folder holding the version folder)")
        check_dataroot(args.dataroot, args.version)
        nuscenes_split(args.dataroot, args.version, args.split)  # names a split with no samples
        return
    tokens = [t.strip() for t in args.scenarios.split(",") if t.strip()]
    if not tokens:
        raise UsageError("--scenarios is empty; give comma-separated names, e.g. --scenarios urban_grid,highway")
    args.scenarios = ",".join(tokens)
    if not 1 <= args.procedural_networks <= HELD_OUT_SEED_OFFSET:
        raise UsageError(f"--procedural-networks must be in 1..{HELD_OUT_SEED_OFFSET}, got {args.procedural_networks}")
    shares = parse_conditions(args.conditions)
    if sum(w for _, w in shares) <= 0:
        raise UsageError(f"--conditions {args.conditions!r}: the shares are all 0; give at least one > 0")
    # Training episode seeds are seed * 100 + 16 * block (+ episode < 16); a rank takes 64 / WORLD_SIZE
    # samples of each block of 64.
    world = max(1, int(os.environ.get("WORLD_SIZE", "1") or 1))
    blocks = -(-args.steps * args.grad_acc * args.batch_size * world // 64)
    last_seed = args.seed * 100 + 16 * blocks
    if last_seed >= EVAL_SEED_OFFSET:
        top = max(0, (EVAL_SEED_OFFSET - 16 * blocks) // 100 - 1)
        raise UsageError(
            f"--seed {args.seed}: this run's training episode seeds reach {last_seed}, into the evaluation "
            f"seeds (>= {EVAL_SEED_OFFSET}); use --seed 0..{top} for {args.steps} steps"
        )
    for tok in sorted(set(tokens)):
        check_trainable(tok)  # loads each scenario file (names the bad one)


def parse_image_hw(text: str) -> tuple[int, int]:
    """``--image-hw H,W``: two positive multiples of 16 (the image encoder's deepest stride)."""
    parts = text.split(",")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise UsageError(f"--image-hw takes H,W in pixels, e.g. 160,320; got {text!r}")
    h, w = (int(p) for p in parts)
    if h < 16 or w < 16 or h % 16 or w % 16:
        raise UsageError(f"--image-hw: height and width must be multiples of 16 and >= 16, got {h},{w}")
    return h, w


def run_config(args: argparse.Namespace) -> BEVCarConfig:
    """The preset ``--config`` with ``--image-hw`` applied."""
    cfg = get_config(args.config)
    if getattr(args, "image_hw", None):
        cfg = dataclasses.replace(cfg, image_hw=parse_image_hw(args.image_hw))
    return cfg


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch (the official scripts seed with 125)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def parse_conditions(text: str) -> tuple[tuple[str, float], ...]:
    """``day:0.7,rain:0.15,night:0.15`` -> (("day", 0.7), ...); raises UsageError naming the form."""
    out = []
    for item in text.split(","):
        name, _, share = item.partition(":")
        try:
            out.append((name.strip(), float(share) if share else 1.0))
        except ValueError:
            raise UsageError(f"--conditions: bad item {item!r}; write NAME:SHARE, e.g. day:0.7,rain:0.15,night:0.15") from None
        if out[-1][0] not in ("day", "rain", "night") or out[-1][1] < 0:
            raise UsageError(f"--conditions: {item!r}: names are day, rain, night and shares >= 0")
    return tuple(out)


def _parse_per_class(text: str, option: str, sim: tuple[float, ...], low: float, high: float, open_range: bool) -> float | tuple[float, ...]:
    """A per-class loss option: 'sim' (the simulator recipe), one float, or seven comma-separated
    floats inside [low, high] (or (low, high) when ``open_range``)."""
    if text == "sim":
        return sim
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"{option}: {text!r} is not 'sim', a number or 7 numbers") from None
    inside = (lambda v: low < v < high) if open_range else (lambda v: low <= v <= high)
    if len(vals) not in (1, 7) or not all(inside(v) for v in vals):
        span = f"({low:g}, {high:g})" if open_range else f"[{low:g}, {high:g}]"
        raise UsageError(f"{option}: give 1 or 7 values in {span}, got {text!r}")
    return vals[0] if len(vals) == 1 else vals


def parse_map_alpha(text: str) -> float | tuple[float, ...]:
    """``--map-focal-alpha``: 'sim' (SIM_MAP_ALPHA), one float, or seven comma-separated floats."""
    return _parse_per_class(text, "--map-focal-alpha", SIM_MAP_ALPHA, 0.0, 1.0, open_range=True)


def parse_map_gamma(text: str) -> float | tuple[float, ...]:
    """``--map-focal-gamma``: 'sim' (SIM_MAP_GAMMA), one float, or seven comma-separated floats."""
    return _parse_per_class(text, "--map-focal-gamma", SIM_MAP_GAMMA, 0.0, 10.0, open_range=False)


def check_trainable(name: str) -> None:
    """Refuse scenarios on networks shipped inside the SUMO package: they are the held-out set."""
    if name == PROCEDURAL or _procedural_kind(name):
        return
    scn = load_scenario(name, validate=False)
    home = Path(sumo_home()).resolve()
    for f in scn.network.files:
        if home in Path(f).resolve().parents:
            raise UsageError(
                f"--scenarios: {name!r} uses {f}, a network shipped with SUMO; those are held out for "
                "evaluation, train on the project's scenarios or 'procedural'"
            )


def block_scenarios(tokens: Sequence[str], block: int, episodes: int, pool: int) -> tuple[str, ...]:
    """The ``episodes`` scenario names of training block ``block``: tokens in turn, each
    'procedural' token the next generated network (``TOKEN_KINDS`` interleaved, seeds cycling below
    ``pool``), each 'procedural:KIND' token the next network of that kind."""
    if pool < 1 or pool > HELD_OUT_SEED_OFFSET:
        raise UsageError(f"--procedural-networks must be in 1..{HELD_OUT_SEED_OFFSET}, got {pool}")
    out = []
    for e in range(episodes):
        k = block * episodes + e
        tok = tokens[k % len(tokens)]
        kind = _procedural_kind(tok)
        if tok != PROCEDURAL and not kind:
            out.append(tok)
            continue
        # j: how many times this token came before, over all rounds of the token list
        j = (k // len(tokens)) * tokens.count(tok) + tokens[: k % len(tokens)].count(tok)
        if kind:
            out.append(procedural_name(kind, j % pool))
        else:  # 'procedural': the kinds in turn
            out.append(procedural_name(TOKEN_KINDS[j % len(TOKEN_KINDS)], (j // len(TOKEN_KINDS)) % pool))
    return tuple(out)


def _procedural_kind(token: str) -> str:
    """KIND of a ``procedural:KIND`` token (the next generated network of one kind), '' for any
    other token; a ``procedural:KIND`` with an unknown KIND is refused, naming the kinds."""
    parts = token.split(":")
    if len(parts) != 2 or parts[0] != PROCEDURAL:
        return ""
    if parts[1] not in KINDS:
        raise UsageError(f"--scenarios: {token!r}: the kind must be one of {list(KINDS)}, e.g. procedural:town")
    return parts[1]


def training_samples(
    args: argparse.Namespace, image_hw: tuple[int, int], rank: int, world: int, skip: int = 0
) -> Iterator[tuple[SensorFrame, BEVTarget]]:
    """An endless, deterministic stream of training samples (this rank's share), from sample ``skip``.

    Simulated blocks depend only on their index, so a resume jumps over whole blocks instead of
    rendering them again (a resume after 2000 samples starts in seconds, not minutes)."""
    if args.data == "sim":
        chunk = 64
        tokens = tuple(args.scenarios.split(","))
        for tok in sorted(set(tokens)):
            check_trainable(tok)
        conditions = parse_conditions(args.conditions) if getattr(args, "conditions", None) else TRAIN_CONDITIONS
        per_block = len(range(rank, chunk, world))  # this rank's samples of one block
        first_block, skip = divmod(skip, per_block)
        for block in itertools.count(first_block):
            seed = args.seed * 100 + block * 16  # 8 episodes per block of 64 frames
            if seed + 16 >= EVAL_SEED_OFFSET:
                raise RuntimeError("training seeds would reach the evaluation seeds; lower --seed")
            names = block_scenarios(tokens, block, 8, getattr(args, "procedural_networks", 60))
            spec = SimStreamSpec(
                names, chunk, seed, image_hw, stride=3, randomise=True, conditions=conditions
            )
            for i, sample in enumerate(sim_frames(spec)):
                if i % world == rank:
                    if skip:
                        skip -= 1
                        continue
                    yield sample
    else:
        ds = nuscenes_split(args.dataroot, args.version, getattr(args, "split", "train"))
        rng = np.random.default_rng(args.seed)
        for _epoch in itertools.count():
            for i in rng.permutation(len(ds)):
                if int(i) % world == rank:
                    if skip:
                        skip -= 1
                        continue
                    yield ds[int(i)]


@lru_cache(maxsize=2)
def nuscenes_split(dataroot: str, version: str, split: str) -> NuScenesFrames:
    """The training split, opened once per process (checked by check_args, then trained on)."""
    return NuScenesFrames(dataroot, version, split)


def init_path(ref: str) -> Path:
    """``--init``: a checkpoint file, or a preset name standing for its shipped weights."""
    if not Path(ref).is_file() and shipped_weights(ref) is not None:
        return shipped_weights(ref)
    return Path(ref)


def make_optimizer(model: BEVCar, args: argparse.Namespace):  # noqa: ANN201
    opt = torch.optim.AdamW(
        [p for p in model.parameters() if p.requires_grad], lr=args.lr, weight_decay=args.weight_decay, eps=1e-8
    )
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=args.lr, total_steps=args.steps + 100, pct_start=0.05, cycle_momentum=False,
        anneal_strategy="linear",
    )  # fmt: skip
    return opt, sched


def resolved_focal(alpha: float | tuple[float, ...], gamma: float | tuple[float, ...]) -> dict[str, list[float]]:
    """The map focal loss's alpha and gamma, one value per map class, as a checkpoint records them."""
    def per_class(v: float | tuple[float, ...]) -> list[float]:
        return [float(x) for x in (v if isinstance(v, tuple) else (v,) * len(MAP_CLASSES))]

    return {"alpha": per_class(alpha), "gamma": per_class(gamma)}


def check_same_focal(latest: Path, saved: dict[str, list[float]] | None, now: dict[str, list[float]]) -> None:
    """Refuse to resume a run with other focal values than it was trained with.

    Why: ``sim`` names a recipe that can change between versions; a resume that silently picked
    up the new values would no longer be the run its first half was. Checkpoints written before
    the values were recorded (no ``map_focal``) cannot be checked and resume as before.
    """
    if saved is None or saved == now:
        return
    for key in ("alpha", "gamma"):
        if saved.get(key) != now[key]:
            values = ",".join(f"{v:g}" for v in saved[key])
            raise UsageError(
                f"--resume: {latest} was trained with map focal {key} {values}, but "
                f"--map-focal-{key} now gives {','.join(f'{v:g}' for v in now[key])}; "
                f"pass --map-focal-{key} {values} to continue the run as it was"
            )


#: Options a resumed run must keep: the optimizer, its schedule and the data stream continue from
#: the checkpoint, so a new value would be ignored (the learning rate) or change the run midway.
RESUME_SAME = (
    "data", "dataroot", "version", "split", "scenarios", "procedural_networks", "conditions", "steps",
    "batch_size", "grad_acc", "lr", "weight_decay", "vehicle_pos_weight", "seed",
)


def check_same_run_args(latest: Path, saved: dict[str, Any] | None, now: dict[str, Any]) -> None:
    """Refuse to resume with another value of an option in :data:`RESUME_SAME` (checkpoints
    without recorded arguments cannot be checked and resume as before)."""
    if not saved:
        return
    diff = [k for k in RESUME_SAME if k in saved and k in now and saved[k] != now[k]]
    if diff:
        flags = " ".join(f"--{k.replace('_', '-')} {saved[k]}" for k in diff)
        raise UsageError(
            f"--resume: {latest} was trained with {flags}; a resumed run keeps its optimizer, schedule and "
            f"data, so {[('--' + k.replace('_', '-')) for k in diff]} would not apply: pass the run's values, or start a new --out"
        )


#: What torchrun (and torch.distributed.launch) sets besides WORLD_SIZE and RANK.
LAUNCH_VARS = ("MASTER_ADDR", "MASTER_PORT")


def check_launch(env: Any) -> None:
    """Refuse distributed-launch variables that no distributed launch set (a stale shell export
    would otherwise hang in init_process_group or fail with a TypeError)."""
    dist = {k: env[k] for k in ("WORLD_SIZE", "RANK", "LOCAL_RANK") if k in env}
    if not dist:
        return
    try:
        world, rank = int(dist.get("WORLD_SIZE", "1")), int(dist.get("RANK", "0"))
    except ValueError:
        raise UsageError(f"distributed-launch variables {dist} must be integers; unset them, or start with torchrun") from None
    if world < 1 or not 0 <= rank < world:
        raise UsageError(f"RANK={rank} WORLD_SIZE={world}: RANK must be in 0..WORLD_SIZE-1; unset them, or start with torchrun")
    missing = [k for k in LAUNCH_VARS if not env.get(k)]
    if world > 1 and missing:
        raise UsageError(
            f"WORLD_SIZE={world} is set but {missing} are not: this is not a distributed launch; start with "
            "torchrun --nproc-per-node N -m bevcar.train ..., or unset WORLD_SIZE and RANK"
        )


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Run (or resume) training; returns the final log line as a dict."""
    rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    device = args.device
    if world > 1:
        torch.distributed.init_process_group("nccl" if device.startswith("cuda") else "gloo")
        if device.startswith("cuda"):
            device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
    if args.threads:
        torch.set_num_threads(args.threads)
    seed_everything(args.seed + rank)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = run_config(args)
    model = BEVCar(cfg).to(device)
    latest = out / "latest.pt"
    # samples the weights had seen before this run (its --init's own total), so a staged model's
    # shipped note counts every stage, not the last one only
    samples_before = 0
    if getattr(args, "init", None) and not (args.resume and latest.is_file()):
        # a project checkpoint of another --image-hw fits: no weight depends on the input size
        init_model, init_meta = load_checkpoint(init_path(args.init), cfg)
        model.load_state_dict(init_model.state_dict())
        samples_before = int(init_meta.get("samples_total", init_meta.get("samples_consumed", 0)))
    opt, sched = make_optimizer(model, args)
    map_alpha = parse_map_alpha(getattr(args, "map_focal_alpha", str(FOCAL_ALPHA)))
    map_gamma = parse_map_gamma(getattr(args, "map_focal_gamma", str(FOCAL_GAMMA)))
    focal = resolved_focal(map_alpha, map_gamma)
    step, consumed = 0, 0
    log_path = out / "log.jsonl"
    if not args.resume and (latest.exists() or log_path.exists()):
        raise UsageError(f"{out} already holds a training run; pass --resume to continue it or choose a new --out")
    if args.resume and latest.is_file():
        ck = torch.load(latest, map_location=device, weights_only=True)
        if ck.get("config") != cfg.to_dict():
            was = ck["config"]
            raise CheckpointError(
                f"{latest} was saved for another config; train it with --config {was['name']} "
                f"--image-hw {was['image_hw'][0]},{was['image_hw'][1]}"
            )
        model.load_state_dict(ck["model_state_dict"])
        opt.load_state_dict(ck["optimizer_state_dict"])
        sched.load_state_dict(ck["scheduler_state_dict"])
        check_same_focal(latest, ck["meta"].get("map_focal"), focal)
        check_same_run_args(latest, ck["meta"].get("train_args"), vars(args))
        step = int(ck["step"])
        consumed = int(ck["meta"]["samples_consumed"])
        samples_before = int(ck["meta"].get("samples_total", consumed)) - consumed
        torch.set_rng_state(ck["torch_rng_state"])  # dropout masks continue as if never stopped
    if args.resume and log_path.exists():
        trim_log(log_path, step)
    net: torch.nn.Module = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(torch.nn.SyncBatchNorm.convert_sync_batchnorm(model))
    model.train()
    samples = training_samples(args, cfg.image_hw, rank, world, skip=consumed)  # resume where the run stopped
    bar = tqdm(total=args.steps, initial=step, desc="train", unit="step", disable=rank != 0, file=sys.stderr)
    last: dict[str, Any] = {}
    stop = min(args.steps, args.stop_at) if args.stop_at else args.steps
    while step < stop:
        opt.zero_grad(set_to_none=True)
        parts_sum: dict[str, float] = {}
        for _ in range(args.grad_acc):
            pairs = [next(samples) for _ in range(args.batch_size)]
            consumed += args.batch_size
            batch = collate([f for f, _ in pairs], cfg.image_hw, model.grid, radar=cfg.use_radar)
            rgb, pix, cam0, radar = batch_to_tensors(batch, device)
            tgt = {k: torch.from_numpy(v).to(device) for k, v in collate_targets([t for _, t in pairs]).items()}
            logits = net(rgb, pix, cam0, radar)
            loss, parts = bevcar_loss(
                logits, tgt, model.ce_weight, model.fc_map_weight, args.vehicle_pos_weight, map_alpha, map_gamma
            )
            (loss / args.grad_acc).backward()
            for k, v in parts.items():
                parts_sum[k] = parts_sum.get(k, 0.0) + v / args.grad_acc
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        sched.step()
        step += 1
        last = {"step": step, "lr": sched.get_last_lr()[0], **parts_sum, "time": time.time()}
        bar.set_postfix(loss=f"{parts_sum['loss']:.3f}")
        bar.update(1)
        if rank == 0:
            records.append(log_path, [last])
            if step % args.save_every == 0 or step == stop:
                meta = {
                    "samples_consumed": consumed, "samples_total": samples_before + consumed,
                    "train_args": vars(args), "map_focal": focal,
                    "note": f"trained {step} steps on {args.data}",
                }  # fmt: skip
                save_checkpoint(
                    latest, model, meta=meta, optimizer=opt, scheduler=sched, step=step,
                    extra={"torch_rng_state": torch.get_rng_state()},
                )  # fmt: skip
    bar.close()
    if world > 1:
        torch.distributed.destroy_process_group()
    return last


def trim_log(log_path: Path, step: int) -> None:
    """Keep the log lines up to the checkpoint's ``step``: the steps after it are trained again.

    A torn last line (a kill mid-write) is dropped with them, by the torn-line rule of
    :mod:`bevcontract.records`.
    """
    kept = [r for r in records.read(log_path).records if r["step"] <= step]
    tmp = log_path.with_name(log_path.name + ".tmp")
    tmp.unlink(missing_ok=True)
    records.append(tmp, kept)
    tmp.touch()
    tmp.replace(log_path)  # atomic: a kill while trimming leaves the old log, not a half one


def export_shipped(run_dir: Path, dst: Path) -> dict[str, Any]:
    """Write ``run_dir/latest.pt`` as a float16 weights-only checkpoint; returns its metadata."""
    src = run_dir / "latest.pt"
    if not src.is_file():
        raise CheckpointError(f"{src} does not exist; train first (python -m bevcar.train --out {run_dir})")
    model, meta = load_checkpoint(src)
    log = records.read(run_dir / "log.jsonl").records
    note = f"trained {meta['step']} steps ({meta['samples_consumed']} samples) on {meta['train_args']['data']}"
    total = int(meta.get("samples_total", meta["samples_consumed"]))
    if total > meta["samples_consumed"]:
        note += f", {total} samples in all with its --init's stages"
    meta = {
        **meta,
        "note": note,
        "train_seconds": round(log[-1]["time"] - log[0]["time"], 1) if len(log) > 1 else None,
        "final_loss": log[-1]["loss"] if log else None,
    }
    save_checkpoint(dst, model, meta=meta, step=meta["step"], half=True)
    return meta


#: Logit offsets tried by :func:`fit_logit_offsets` (0.25 apart).
OFFSET_GRID: tuple[float, ...] = tuple(round(-4.0 + 0.25 * i, 2) for i in range(33))


#: IoU (0..1): a class the network does not rank (IoU 0 -> 0.001 by flooding the grid) keeps its bias.
MIN_OFFSET_GAIN: float = 0.01


def fit_logit_offsets(probs: np.ndarray, targets: Sequence[BEVTarget]) -> tuple[list[float], list[float], list[float]]:
    """Per output channel, the logit offset that maximises the dataset IoU at the official threshold.

    Why: the focal loss's minimiser sits below p = 0.4 on uncertain thin-class cells, so a network
    that ranks them well still scores IoU 0; shifting a channel's output bias moves its operating
    point onto the official threshold (map p >= 0.4, vehicle p > 0.5 inside the valid mask) without
    touching the ranking. ``probs``: (N, 8, Z, X) probabilities of training-stream frames.
    Returns (offsets, IoU before, IoU after), one entry per OUTPUT_CHANNELS channel, IoU in [0, 1].
    """
    eps = 1e-6
    logit = np.log(np.clip(probs, eps, 1 - eps)) - np.log(np.clip(1 - probs, eps, 1 - eps))  # (N, 8, Z, X)
    tmap = np.stack([t.map for t in targets]).astype(bool)  # (N, 7, Z, X)
    tveh = np.stack([t.vehicle for t in targets]).astype(bool).reshape(len(targets), *probs.shape[2:])
    valid = np.stack([t.valid for t in targets]).astype(bool).reshape(tveh.shape)
    offsets, before, after = [], [], []
    for c in range(probs.shape[1]):
        if c == VEHICLE_CHANNEL:
            x, t, cut, strict = logit[:, c][valid], tveh[valid], VEHICLE_THRESHOLD, True
        else:
            x, t, cut, strict = logit[:, c].ravel(), tmap[:, c].ravel(), MAP_THRESHOLD, False
        thr = float(np.log(cut / (1 - cut)))

        def iou(d: float, x: np.ndarray = x, t: np.ndarray = t, thr: float = thr, strict: bool = strict) -> float:
            pos = x + d > thr if strict else x + d >= thr
            union = int((pos | t).sum())
            return int((pos & t).sum()) / union if union else 0.0

        scores = [iou(d) for d in OFFSET_GRID]
        best = int(np.argmax(scores))
        flood = float(t.mean())  # IoU of calling every cell positive: an offset must beat it
        keep = bool(t.any()) and scores[best] >= max(iou(0.0), flood) + MIN_OFFSET_GAIN
        offsets.append(float(OFFSET_GRID[best]) if keep else 0.0)
        before.append(iou(0.0))
        after.append(scores[best] if keep else before[-1])
    return offsets, before, after


def calibration_spec(args: argparse.Namespace, consumed: int, frames: int, image_hw: tuple[int, int]) -> SimStreamSpec:
    """``frames`` training-stream frames the run has not trained on: the 8 episodes of the block
    after the last one it consumed (training seeds and networks), a few keyframes of each, so
    the calibration sees 8 networks and their conditions rather than one episode."""
    block = consumed // 64 + 1
    tokens = tuple(args.scenarios.split(","))
    names = block_scenarios(tokens, block, 8, getattr(args, "procedural_networks", 60))
    conditions = parse_conditions(args.conditions) if getattr(args, "conditions", None) else TRAIN_CONDITIONS
    seed = args.seed * 100 + block * 16
    if seed + 16 >= EVAL_SEED_OFFSET:
        raise UsageError("--calibrate: the next training block would reach the evaluation seeds")
    return SimStreamSpec(
        names, frames, seed, image_hw, stride=3, randomise=True, conditions=conditions,
        frames_per_episode=max(1, -(-frames // 8)),
    )  # fmt: skip


def calibrate_export(dst: Path, frames: int, threads: int) -> dict[str, Any]:
    """Fit per-channel logit offsets on ``frames`` unseen training-stream frames
    (:func:`calibration_spec`; never an evaluation scene), fold them into the output bias of the
    shipped checkpoint ``dst`` and record them in its metadata."""
    if threads:
        torch.set_num_threads(threads)
    model, meta = load_checkpoint(dst)
    args = argparse.Namespace(**meta["train_args"])
    if args.data != "sim":
        raise UsageError("--calibrate needs a run trained on --data sim (it renders training-stream frames)")
    spec = calibration_spec(args, int(meta["samples_consumed"]), frames, model.config.image_hw)
    pairs = list(sim_frames(spec))
    with torch.no_grad():
        probs = np.concatenate([predict(model, [f]) for f, _ in pairs])  # (N, 8, Z, X)
    offsets, before, after = fit_logit_offsets(probs, [t for _, t in pairs])
    bias = model.shared_decoder.segmentation_head[-1].bias  # (8,) output bias, one per channel
    with torch.no_grad():
        bias += torch.tensor(offsets, dtype=bias.dtype)
    meta = {
        **meta,
        "logit_offsets": dict(zip(OUTPUT_CHANNELS, offsets, strict=True)),
        "calibration": {
            "frames": frames,
            "scenarios": list(spec.scenarios),
            "seed": spec.seed,
            "iou_before": dict(zip(OUTPUT_CHANNELS, before, strict=True)),
            "iou_after": dict(zip(OUTPUT_CHANNELS, after, strict=True)),
        },
    }
    save_checkpoint(dst, model, meta=meta, step=meta["step"], half=True)
    return meta
