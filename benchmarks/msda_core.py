"""Multi-scale deformable attention core alone: CPU kernel vs plain-PyTorch reference, forward
and forward+backward, at the shapes of the 448 x 896 configs and of ``tiny`` (interleaved in one
process so both see the same machine load).

    .venv/bin/python benchmarks/msda_core.py [--repeats 3] [--threads 2] [--cases cross448,bev200]
        [--clock cpu]   (process CPU seconds: with --threads 1, robust to other load)
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from bevcar.network.deform_attn import ms_deform_attn_core, ms_deform_attn_reference

# name -> (N, Lq, M, D, shapes, P)
CASES = {
    "cross448": (6, 12000, 8, 16, [(112, 224), (56, 112), (28, 56), (56, 112)], 8),
    "bev200": (1, 40000, 8, 16, [(200, 200)], 4),
    "cross-tiny": (6, 3000, 4, 8, [(28, 56), (14, 28), (7, 14), (14, 28)], 8),
    "bev-tiny": (1, 10000, 4, 8, [(100, 100)], 4),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--backward", action="store_true", help="also time forward+backward")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall")
    args = ap.parse_args(argv)
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    torch.set_num_threads(args.threads)
    os.environ.setdefault("BEVCAR_MSDA", "kernel")
    g = torch.Generator().manual_seed(0)
    for name in args.cases.split(","):
        N, Lq, M, D, shapes, P = CASES[name]
        S, L = sum(h * w for h, w in shapes), len(shapes)
        value = torch.randn(N, S, M, D, generator=g)
        loc = torch.rand(N, Lq, M, L, P, 2, generator=g) * 1.2 - 0.1
        aw = torch.rand(N, Lq, M, L, P, generator=g)
        modes = [("fwd", False)] + ([("fwd+bwd", True)] if args.backward else [])
        for label, bwd in modes:
            times: dict[str, list[float]] = {"kernel": [], "reference": []}
            for _ in range(args.repeats):
                for path, fn in (("kernel", ms_deform_attn_core), ("reference", ms_deform_attn_reference)):
                    ins = [t.clone().requires_grad_(bwd) for t in (value, loc, aw)]
                    t0 = clock()
                    with torch.set_grad_enabled(bwd):
                        out = fn(ins[0], shapes, ins[1], ins[2])
                        if bwd:
                            out.sum().backward()
                    times[path].append(clock() - t0)
            k, r = (statistics.median(times[p]) for p in ("kernel", "reference"))
            print(f"{name:11s} {label:8s} {args.clock} kernel {k:8.3f} s  reference {r:8.3f} s  x{r / k:5.1f}  "
                  f"loadavg {os.getloadavg()[0]:.1f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
