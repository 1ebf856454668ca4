"""Worker mode's cost: per-frame time of a model served by another interpreter against the same
model in process.

Why: ``--model SPEC@PYTHON`` copies every frame through a pipe into the worker and the
probabilities back. For a real network (tens to hundreds of ms per frame) that copy should be
noise; this measures it, on simulated frames at the default camera size and at a larger one.

Usage::

    .venv/bin/python benchmarks/worker_overhead.py [--frames 8] [--repeats 5] [--sizes 112x224,450x800]

The model is trivial on purpose (numpy, defined in this file, which is also the worker's factory
spec: ``benchmarks/worker_overhead.py:build``): it reads every image byte and the radar points and
returns all eight channels, so the time left over is the transport's. The worker runs on this same
interpreter (``sys.executable``). Per size it prints the median ms per frame in process and through
the worker (one frame per predict, the two interleaved frame by frame so load changes hit both),
the overhead and the ratio, the bytes of one request and one reply message, and the load average
before and after (timings are wall-clock on a shared machine: quote them with the load).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


class TrivialModel:
    """All eight channels from the images' mean and the radar point count (reads every byte)."""

    name = "trivial"
    channels = (
        "drivable_area", "carpark_area", "ped_crossing", "walkway", "stop_line", "road_divider",
        "lane_divider", "vehicle",
    )  # fmt: skip
    needs = {"cameras": True, "radar": True, "image_hw": None, "history": 0, "device": "cpu"}

    def predict(self, frames):  # noqa: ANN001, ANN201 - numpy only, as a worker-side model is
        out = np.empty((len(frames), 8, 200, 200), np.float32)
        for i, f in enumerate(frames):
            out[i] = f.images.mean() / 255.0
            out[i, 7] = min(1.0, len(f.radar.points) / 3500.0)
        return out


def build() -> TrivialModel:
    return TrivialModel()


def load() -> str:
    return "load {:.2f} {:.2f} {:.2f} on {} cores".format(*os.getloadavg(), os.cpu_count())


#: A child that says it is ready, reads N bytes from stdin into one buffer, then answers one byte.
_PIPE_READER = (
    "import os, sys\n"
    "n = int(sys.argv[1]); buf = memoryview(bytearray(n)); f = os.fdopen(0, 'rb', buffering=0); got = 0\n"
    "os.write(1, b'r')\n"
    "while got < n:\n"
    "    got += f.readinto(buf[got:]) or n\n"
    "os.write(1, b'x')\n"
)


def pipe_ceiling(n_bytes: int = 64 << 20) -> float:
    """GB/s of a bare pipe into another python right now (the transport's ceiling)."""
    import subprocess

    proc = subprocess.Popen([sys.executable, "-c", _PIPE_READER, str(n_bytes)], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    assert proc.stdin is not None and proc.stdout is not None
    data = bytes(n_bytes)
    proc.stdout.read(1)  # started
    t0 = time.perf_counter()
    proc.stdin.write(data)
    proc.stdin.flush()
    proc.stdout.read(1)
    dt = time.perf_counter() - t0
    proc.stdin.close()
    proc.wait()
    return n_bytes / dt / 1e9


def run_size(hw: tuple[int, int], n_frames: int, repeats: int) -> None:
    from bevcar.models.worker import WorkerModel
    from sim.frame_source import SimStreamSpec, sim_frames

    frames = [f for f, _ in sim_frames(SimStreamSpec(scenarios=("urban_grid",), frames=n_frames, seed=0, image_hw=hw))]
    local = build()
    print(f"\n{hw[0]}x{hw[1]}: {len(frames)} frames, {frames[0].images.nbytes / 1e6:.2f} MB of images and "
          f"{len(frames[0].radar)} radar returns per frame; {load()}")  # fmt: skip
    with WorkerModel(sys.executable, f"{Path(__file__).resolve()}:build", {}) as worker:
        for f in frames[:2]:  # warm-up (and a check that both give the same)
            assert np.array_equal(worker.predict([f]), local.predict([f]))
        t_local, t_worker = [], []
        for _ in range(repeats):
            for f in frames:
                t0 = time.perf_counter()
                local.predict([f])
                t1 = time.perf_counter()
                worker.predict([f])
                t2 = time.perf_counter()
                t_local.append((t1 - t0) * 1e3)
                t_worker.append((t2 - t1) * 1e3)
        req, rep = worker.last_request_bytes, worker.last_reply_bytes
    m_local, m_worker = statistics.median(t_local), statistics.median(t_worker)
    print(f"  in process : {m_local:8.2f} ms/frame (median of {len(t_local)})")
    print(f"  worker     : {m_worker:8.2f} ms/frame")
    print(f"  overhead   : {m_worker - m_local:8.2f} ms/frame, ratio {m_worker / m_local:.2f}x")
    rate = (req + rep) / max(1e-9, (m_worker - m_local) / 1e3) / 1e9
    print(f"  message    : request {req / 1e6:.3f} MB, reply {rep / 1e6:.3f} MB; (request + reply) / overhead = {rate:.2f} GB/s")
    print(f"  {load()}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=8, help="simulated frames per size")
    p.add_argument("--repeats", type=int, default=5, help="passes over the frames")
    p.add_argument("--sizes", default="112x224,450x800", help="camera sizes HxW, comma separated")
    args = p.parse_args()
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}; {load()}")
    print(f"bare pipe into another python: {pipe_ceiling():.2f} GB/s")
    for size in args.sizes.split(","):
        h, w = (int(v) for v in size.lower().split("x"))
        run_size((h, w), args.frames, args.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
