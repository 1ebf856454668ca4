"""Does ``torch.compile`` (inductor, CPU) speed up a BEVCar forward? Eager against compiled copies.

Why: ``torch.compile`` is one of the CPU options for the network's speed. Only the convolution
stacks are compiled: the radar encoder calls oneDNN directly and the deformable attention is a
C++ extension, and both break a whole-model graph (``torch.compile(model)`` fails at the radar
encoder's ``torch.mkldnn_convolution``). Eager and compiled copies of one model with the same
weights run in alternation, so load drifts hit both alike. Prints the medians of wall and process
CPU seconds per forward, the first (compiling) call and the largest logit deviation.

    .venv/bin/python benchmarks/torch_compile.py [--config tiny] [--threads 2] [--rounds 15] [--freeze]
        [--modules encoder,feat_enc_dec,shared_decoder,imgs_bev_compressor]
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from forward import bench_frame  # noqa: E402

from bevcar.data.pipeline import collate  # noqa: E402
from bevcar.network.config import get_config  # noqa: E402
from bevcar.network.model import BEVCar  # noqa: E402
from bevcar.predictor import batch_to_tensors  # noqa: E402

CONV_STACKS = "encoder,feat_enc_dec,shared_decoder,imgs_bev_compressor"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=15, help="alternating eager / compiled calls each")
    ap.add_argument("--modules", default=CONV_STACKS, help="BEVCar attributes to compile")
    ap.add_argument("--freeze", action="store_true", help="inductor weight freezing (inference only)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.freeze:
        import torch._inductor.config as inductor_config

        inductor_config.freezing = True
    torch.manual_seed(0)
    cfg = get_config(args.config)
    eager = BEVCar(cfg).eval()
    compiled = copy.deepcopy(eager)
    names = [n for n in args.modules.split(",") if n]
    for name in names:
        setattr(compiled, name, torch.compile(getattr(compiled, name)))
    rgb, pix, cam0, radar = batch_to_tensors(collate([bench_frame()], cfg.image_hw, eager.grid, radar=cfg.use_radar))
    wall: dict[str, list[float]] = {"eager": [], "compiled": []}
    cpu: dict[str, list[float]] = {"eager": [], "compiled": []}
    with torch.no_grad():
        ref = eager(rgb, pix, cam0, radar)  # warm-up: geometry cache, kernel build
        t0 = time.perf_counter()
        out = compiled(rgb, pix, cam0, radar)
        first = time.perf_counter() - t0
        for _ in range(args.rounds):
            for key, model in (("eager", eager), ("compiled", compiled)):
                t, c = time.perf_counter(), time.process_time()
                model(rgb, pix, cam0, radar)
                wall[key].append(time.perf_counter() - t)
                cpu[key].append(time.process_time() - c)
    med = {k: (statistics.median(wall[k]), statistics.median(cpu[k])) for k in wall}
    print(f"{cfg.name}: {args.threads} threads, freeze={args.freeze}, compiled {names}, "
          f"{args.rounds} rounds, load {os.getloadavg()[0]:.2f}")  # fmt: skip
    for key in ("eager", "compiled"):
        print(f"  {key:9s} wall {med[key][0]:.3f} s   cpu {med[key][1]:.3f} s")
    print(f"  first compiled call {first:.1f} s; speed-up wall {med['eager'][0] / med['compiled'][0]:.2f}x, "
          f"cpu {med['eager'][1] / med['compiled'][1]:.2f}x; max |logit difference| {(out - ref).abs().max():.2e}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
