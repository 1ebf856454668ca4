"""One-command check of the network on a CUDA machine (or, with ``--quick``, a smoke run on the CPU).

Why: the released DINOv2 model is meant to run on a GPU (paper: 382 ms per frame on an A100; the
target here is <= 100 ms on an H100 in fp32/TF32), and GPU time is scarce. This script needs
only torch, timm, numpy, Pillow (and SciPy / OpenCV for the corruption grid); it imports no
simulator, map or dataset package. Sections, each printed as it finishes:

1. golden: the official golden fixtures (``$SHARED/fixtures/official-golden``) on the device in
   strict fp32 (TF32 off), judged by the golden tolerance of ``tests/golden_check.py``; the same
   logits in TF32 and bf16 autocast are judged against the golden logits by the same rule.
2. forward: median latency and peak memory of every config, batch 1, in fp32, TF32 and bf16
   autocast, with the deviation of the TF32 / bf16 logits from the fp32 ones (golden rule).
3. main job: a few frames of ``python -m bevcar.robustness --device DEVICE`` (needs the
   simulator packages; reported as not runnable otherwise), then the same network work done
   in-process: one frame through a grid of corruptions, network on the device.
4. train: optimiser steps per second of ``tiny`` and ``bevcar-dinov2`` (fp32/TF32 and bf16).

    python benchmarks/gpu_check.py --device cuda [--shared ../shared] [--json out.json]
    python benchmarks/gpu_check.py --device cpu --quick      # smoke run (tiny only, seconds)
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "tests", ROOT / "benchmarks"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))
# Run as a script, this folder would shadow the corruptions package with corruptions.py.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent] + [
    str(Path(__file__).resolve().parent)
]

from bevcontract import BEVTarget  # noqa: E402
from bevcar.data.pipeline import collate, collate_targets  # noqa: E402
from bevcar.network.config import PRESETS, get_config  # noqa: E402
from bevcar.network.losses import bevcar_loss  # noqa: E402
from bevcar.network.model import BEVCar  # noqa: E402
from bevcar.predictor import batch_to_tensors  # noqa: E402
from forward import bench_frame  # noqa: E402
from golden_check import tolerance_report  # noqa: E402
from golden_rule import rule_state_dict  # noqa: E402

ALL_CONFIGS = ("tiny", "bevcar-resnet101", "camera-only", "bevcar-dinov2")
PRECISIONS = ("fp32", "tf32", "bf16")
GRID_CORRUPTIONS = ("radar_dropout", "radar_ghosts", "brightness", "motion_blur", "camera_crash", "fog")


def log(msg: str) -> None:
    """Print at once (the check's output is read while it runs)."""
    print(msg, flush=True)


@contextlib.contextmanager
def precision(device: str, mode: str) -> Iterator[None]:
    """fp32 = strict float32 matmuls/convs; tf32 = TF32 allowed (CUDA); bf16 = bf16 autocast."""
    cuda = device.startswith("cuda")
    old = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32) if cuda else None
    if cuda:
        tf32 = mode in ("tf32", "bf16")
        torch.backends.cuda.matmul.allow_tf32 = tf32
        torch.backends.cudnn.allow_tf32 = tf32
    try:
        if mode == "bf16":
            with torch.autocast(device_type="cuda" if cuda else "cpu", dtype=torch.bfloat16):
                yield
        else:
            yield
    finally:
        if old is not None:
            torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old


def timed(fn: Callable[[], object], device: str, repeats: int) -> tuple[float, list[float]]:
    """(first call s, warm call times s) with device synchronisation around each call."""
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    times = []
    for _ in range(repeats + 1):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t0)
    return times[0], times[1:]


def peak_reset(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()


def peak_gb(device: str) -> float:
    if device.startswith("cuda"):
        return torch.cuda.max_memory_allocated() / 2**30
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def deviation(logits: torch.Tensor, ref: torch.Tensor) -> str:
    """Golden-rule verdict of ``logits`` against ``ref`` (std of ``ref`` sets the scale)."""
    a, r = logits.float().cpu().numpy(), ref.float().cpu().numpy()
    rep = tolerance_report(a, r, float(r.std()))
    return f"{'ok  ' if rep['ok'] else 'MISS'} mean {rep['mean']:.2e} max {rep['max']:.2e} within {rep['frac_within']:.4f}"


# ---------------------------------------------------------------------------------------- golden


def golden_inputs(z: dict[str, np.ndarray], device: str):  # noqa: ANN201
    """The fixture's stored forward arguments as device tensors (as tests/golden_check.py feeds them)."""
    images = torch.from_numpy(z["raw_images_u8"]).float().div(255.0)
    rgb = images.permute(0, 3, 1, 2).contiguous()[[1, 0, 2, 3, 4, 5]][None] - 0.5
    radar = None
    if "fwd_rad_voxel_features" in z:
        radar = tuple(
            torch.from_numpy(a)[None].to(device)
            for a in (z["fwd_rad_voxel_features"][0], z["fwd_rad_voxel_coords"][0])
        ) + (torch.from_numpy(z["fwd_rad_num_voxels"]).to(device),)
    return rgb.to(device), torch.from_numpy(z["fwd_pix_T_cams"]).to(device), torch.from_numpy(z["fwd_cam0_T_camXs"]).to(device), radar


def golden_section(device: str, shared: Path, configs: list[str]) -> dict:
    fixtures = shared / "fixtures" / "official-golden"
    reference = shared / "reference"
    results: dict[str, dict] = {}
    if not fixtures.is_dir():
        log(f"golden: skipped, no fixtures at {fixtures} (pass --shared DIR holding fixtures/ and reference/)")
        return results
    for name in configs:
        npz = fixtures / f"{name}.npz"
        if not npz.is_file():
            continue
        meta = json.loads(npz.with_suffix(".json").read_text())
        manifest = json.loads((reference / f"bevcar-checkpoint-manifest-{name}.json").read_text())
        model = BEVCar(get_config(name))
        model.load_state_dict(rule_state_dict(manifest), strict=True)
        model.to(device).eval()
        z = dict(np.load(npz))
        rgb, pix, cam0, radar = golden_inputs(z, device)
        golden = torch.from_numpy(z["out_logits"])
        std = meta["arrays"]["out_logits"]["stats"]["std"]
        row = {}
        for mode in PRECISIONS:
            with torch.no_grad(), precision(device, mode):
                t0 = time.perf_counter()
                out = model(rgb, pix, cam0, radar).float().cpu()
                dt = time.perf_counter() - t0
            rep = tolerance_report(out.numpy(), golden.numpy(), std)
            row[mode] = rep
            log(f"golden  {name:18s} {mode:5s} {'PASS' if rep['ok'] else 'FAIL'}  mean {rep['mean']:.2e} "
                f"max {rep['max']:.2e} within {rep['frac_within']:.4f}  ({dt:.1f} s)")  # fmt: skip
        results[name] = row
        del model
        if device.startswith("cuda"):
            torch.cuda.empty_cache()
    return results


# --------------------------------------------------------------------------------------- forward


def forward_section(device: str, configs: list[str], repeats: int) -> dict:
    results: dict[str, dict] = {}
    frame = bench_frame()
    for name in configs:
        cfg = get_config(name)
        torch.manual_seed(0)
        model = BEVCar(cfg).to(device).eval()
        rgb, pix, cam0, radar = batch_to_tensors(collate([frame], cfg.image_hw, model.grid, radar=cfg.use_radar), device)
        ref = None
        for mode in PRECISIONS:
            peak_reset(device)
            out: list[torch.Tensor] = []

            def call() -> None:
                with torch.no_grad(), precision(device, mode):
                    out[:] = [model(rgb, pix, cam0, radar)]

            cold, warm = timed(call, device, repeats)
            med = statistics.median(warm)
            if mode == "fp32":
                ref = out[0].float()
            dev = "" if mode == "fp32" else "  vs fp32: " + deviation(out[0], ref)
            results.setdefault(name, {})[mode] = {"cold_s": cold, "median_s": med, "peak_gb": peak_gb(device)}
            log(f"forward {name:18s} {mode:5s} median {1000 * med:9.1f} ms (cold {cold:6.2f} s) "
                f"peak {peak_gb(device):5.2f} GB{dev}")  # fmt: skip
        del model
        if device.startswith("cuda"):
            torch.cuda.empty_cache()
    return results


# -------------------------------------------------------------------------------------- main job


def main_job_section(device: str, frames: int, quick: bool) -> dict:
    res: dict[str, object] = {}
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "bevcar.robustness", "--model", "tiny", "--frames", str(frames),
               "--corruption", "radar_dropout,brightness" if quick else "all", "--severity", "3" if quick else "1,5",
               "--device", device, "--out", str(Path(tmp) / "run")]  # fmt: skip
        t0 = time.perf_counter()
        try:
            p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240)
            rc, tail = p.returncode, ((p.stderr or p.stdout).strip().splitlines() or [""])[-1]
        except subprocess.TimeoutExpired:
            rc, tail = -1, "timed out after 240 s"
        dt = time.perf_counter() - t0
        res["robustness"] = {"rc": rc, "s": dt, "tail": tail}
        if rc == 0:
            log(f"mainjob python -m bevcar.robustness {' '.join(cmd[3:-2])}: {dt:.1f} s")
        else:
            log(f"mainjob python -m bevcar.robustness not runnable here (rc {rc}): {tail[:160]}")
    # The network side of the job in-process: one frame through a corruption grid.
    try:
        from corruptions import apply  # noqa: PLC0415 - needs SciPy/OpenCV, optional on a bare GPU box
    except ImportError as err:
        log(f"mainjob corruption grid skipped: {err}")
        return res
    cfg = get_config("tiny")
    torch.manual_seed(0)
    model = BEVCar(cfg).to(device).eval()
    clean = bench_frame()
    names = GRID_CORRUPTIONS[:2] if quick else GRID_CORRUPTIONS
    sevs = (3,) if quick else (1, 2, 3, 4, 5)
    t_corrupt = t_net = 0.0
    n = 0
    with torch.no_grad():
        model(*batch_to_tensors(collate([clean], cfg.image_hw, model.grid), device))
        for name in names:
            for sev in sevs:
                t0 = time.perf_counter()
                f = apply(clean, name, sev, seed=0)
                batch = batch_to_tensors(collate([f], cfg.image_hw, model.grid), device)
                t1 = time.perf_counter()
                torch.sigmoid(model(*batch)).cpu()
                t_net += time.perf_counter() - t1
                t_corrupt += t1 - t0
                n += 1
    log(f"mainjob corruption grid, tiny, {n} variants of one frame: corrupt+collate {1000 * t_corrupt / n:.0f} ms, "
        f"network {1000 * t_net / n:.1f} ms per variant")  # fmt: skip
    res["grid"] = {"variants": n, "corrupt_ms": 1000 * t_corrupt / n, "network_ms": 1000 * t_net / n}
    return res


# ----------------------------------------------------------------------------------------- train


def train_section(device: str, configs: list[str], steps: int) -> dict:
    results: dict[str, dict] = {}
    frame = bench_frame()
    veh = np.zeros((200, 200), np.uint8)
    veh[110:118, 95:100] = 1
    for name in configs:
        cfg = get_config(name)
        torch.manual_seed(0)
        model = BEVCar(cfg).to(device).train()
        opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
        bs = 2 if name.startswith("tiny") else 1
        batch = batch_to_tensors(collate([frame] * bs, cfg.image_hw, model.grid, radar=cfg.use_radar), device)
        tg = collate_targets([BEVTarget(veh, np.zeros((7, 200, 200), np.uint8), np.ones_like(veh))] * bs)
        tgt = {k: torch.from_numpy(v).to(device) for k, v in tg.items()}
        for mode in ("tf32", "bf16"):
            peak_reset(device)

            def step() -> None:
                with precision(device, mode):
                    loss, _ = bevcar_loss(model(*batch), tgt, model.ce_weight, model.fc_map_weight)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()

            cold, warm = timed(step, device, steps)
            med = statistics.median(warm)
            results.setdefault(name, {})[mode] = {"steps_per_s": 1.0 / med, "samples_per_s": bs / med}
            log(f"train   {name:18s} {mode:5s} batch {bs}: {1.0 / med:7.2f} steps/s ({bs / med:.2f} samples/s), "
                f"cold {cold:.1f} s, peak {peak_gb(device):5.2f} GB")  # fmt: skip
        del model, opt
        if device.startswith("cuda"):
            torch.cuda.empty_cache()
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--quick", action="store_true", help="tiny only, one repeat: a smoke run (CPU-friendly)")
    ap.add_argument("--shared", type=Path, default=Path(os.environ.get("BEVCAR_SHARED", ROOT.parent / "shared")),
                    help="folder with fixtures/official-golden and reference (default ../shared)")  # fmt: skip
    ap.add_argument("--golden-configs", help="comma list (default: all on CUDA, none with --quick)")
    ap.add_argument("--configs", help="forward configs (default: all; tiny with --quick)")
    ap.add_argument("--repeats", type=int, help="warm forward calls per config and precision (default 5; 1 quick)")
    ap.add_argument("--sections", default="golden,forward,mainjob,train")
    ap.add_argument("--threads", type=int, default=2, help="CPU threads (CPU device)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print(f"error: --device {args.device} but torch sees no CUDA device; use --device cpu --quick", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    quick = args.quick
    golden_cfgs = args.golden_configs.split(",") if args.golden_configs else ([] if quick else list(PRESETS)[:3])
    configs = args.configs.split(",") if args.configs else (["tiny"] if quick else list(ALL_CONFIGS))
    repeats = args.repeats or (1 if quick else 5)
    sections = set(args.sections.split(","))
    dev_name = torch.cuda.get_device_name() if args.device.startswith("cuda") else f"cpu ({os.cpu_count()} cores)"
    log(f"gpu_check: torch {torch.__version__}, device {args.device} = {dev_name}, quick={quick}, "
        f"loadavg {os.getloadavg()[0]:.1f}")  # fmt: skip
    t_start = time.perf_counter()
    out: dict[str, object] = {"device": dev_name, "torch": torch.__version__}
    if "golden" in sections and golden_cfgs:
        out["golden"] = golden_section(args.device, args.shared, golden_cfgs)
    if "forward" in sections:
        out["forward"] = forward_section(args.device, configs, repeats)
    if "mainjob" in sections:
        out["mainjob"] = main_job_section(args.device, 1 if quick else 3, quick)
    if "train" in sections:
        out["train"] = train_section(args.device, ["tiny"] if quick else ["tiny", "bevcar-dinov2"], 1 if quick else 5)
    log(f"gpu_check done in {time.perf_counter() - t_start:.0f} s")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
