"""Where a BEVCar forward (and, for small configs, backward) spends its time, stage by stage.

Wall time is accumulated by forward hooks on the submodules that make up the network, grouped
into stages (image encoder, radar encoder, ray lifting, the lifting blocks' self-attention /
cross-attention / FFN, fusion, BEV decoder). Shares are of the whole forward; the top operators
of one forward under torch.profiler are printed as well.

    .venv/bin/python benchmarks/profile_network.py [--config tiny] [--repeats 3] [--msda kernel|reference]
        [--threads 1 --clock cpu]

``--clock cpu`` accumulates process CPU seconds instead of wall seconds: with one thread on a
loaded machine it still shows what each stage costs on an idle core.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from forward import bench_frame  # noqa: E402

from bevcar.data.pipeline import collate  # noqa: E402
from bevcar.network.config import get_config  # noqa: E402
from bevcar.network.model import BEVCar  # noqa: E402
from bevcar.predictor import batch_to_tensors  # noqa: E402

# (attribute path on BEVCar, stage name); hooks sit on these so the stages do not overlap.
STAGES = (
    ("encoder", "image encoder"),
    ("img_feats_compr_4", "image encoder"),
    ("img_feats_compr_8", "image encoder"),
    ("img_feats_compr_16", "image encoder"),
    ("img_feats_compr_32", "image encoder"),
    ("radar_encoder", "radar encoder"),
    ("imgs_bev_compressor", "height compression"),
    ("image_based_query_attention", "radar-guided init attn"),
    ("self_attn_layers_encoder", "lift: self-attn"),
    ("cross_attn_layers_encoder", "lift: camera cross-attn"),
    ("ffn_layers_encoder", "lift: ffn"),
    ("norm1_layers_encoder", "layer norms"),
    ("norm2_layers_encoder", "layer norms"),
    ("norm3_layers_encoder", "layer norms"),
    ("self_attn_layers_fuser", "fuse: self-attn"),
    ("fusing_attn_layers_fuser", "fuse: fusion attn"),
    ("ffn_layers_fuser", "fuse: ffn"),
    ("norm1_layers_fuser", "layer norms"),
    ("norm2_layers_fuser", "layer norms"),
    ("norm3_layers_fuser", "layer norms"),
    ("feat_enc_dec", "BEV enc-dec"),
    ("shared_decoder", "shared decoder"),
)


def attach_timers(model: BEVCar, acc: dict[str, float], clock=time.perf_counter) -> None:  # noqa: ANN001
    """Forward pre/post hooks that add each stage module's time (by ``clock``) into ``acc``."""
    for attr, stage in STAGES:
        mod = getattr(model, attr, None)
        if mod is None:
            continue
        mods = list(mod) if isinstance(mod, torch.nn.ModuleList) else [mod]
        for m in mods:
            start: list[float] = []
            m.register_forward_pre_hook(lambda _m, _i, s=start: s.append(clock()))
            m.register_forward_hook(
                lambda _m, _i, _o, s=start, k=stage: acc.__setitem__(k, acc[k] + clock() - s.pop())
            )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--msda", choices=("kernel", "reference"), default=None)
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall", help="wall seconds or process CPU seconds")
    ap.add_argument("--ops", type=int, default=15, help="top operators to list (0: skip torch.profiler)")
    args = ap.parse_args(argv)
    if args.msda:
        os.environ["BEVCAR_MSDA"] = args.msda
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = get_config(args.config)
    model = BEVCar(cfg).eval()
    batch = collate([bench_frame()], cfg.image_hw, model.grid, radar=cfg.use_radar)
    rgb, pix, cam0, radar = batch_to_tensors(batch)
    acc: dict[str, float] = defaultdict(float)
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    totals = []
    with torch.no_grad():
        model(rgb, pix, cam0, radar)  # warm-up: geometry cache, kernel build
        attach_timers(model, acc, clock)
        for _ in range(args.repeats):
            t0 = clock()
            model(rgb, pix, cam0, radar)
            totals.append(clock() - t0)
    total = sum(totals)
    print(f"{args.config}: forward median {statistics.median(totals):.3f} {args.clock} s over {args.repeats}, "
          f"{args.threads} threads, loadavg {os.getloadavg()[0]:.2f}")  # fmt: skip
    named = sum(acc.values())
    rows = sorted(acc.items(), key=lambda kv: -kv[1]) + [("(glue: lifting, gathers, reshapes)", total - named)]
    for stage, t in rows:
        print(f"  {stage:36s} {t / args.repeats:8.3f} s  {100 * t / total:5.1f} %")
    if args.ops:
        with torch.no_grad(), torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            model(rgb, pix, cam0, radar)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.ops))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
