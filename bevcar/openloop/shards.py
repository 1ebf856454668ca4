"""``--jobs N`` of the open-loop job: N shard processes of the same command on this machine.

Why a module of its own: it starts and watches operating-system processes (the job itself, by
its module name), which nothing else in the evaluation does.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from tqdm import tqdm

from bevcar.openloop.config import JOB, EvalArgs


def run_shard_processes(args: EvalArgs, argv: Sequence[str], log: Callable[[str], None] = print) -> str | None:
    """Evaluate ``--jobs N`` as N shard processes of this same command; None when all succeeded
    (the caller then merges), else one line naming the failed shard and its log.

    Why processes and not threads: most of a frame outside the network (corruptions, collation,
    IoU counting, the simulator) runs in single-threaded NumPy/OpenCV, so one process leaves a
    core idle there; N shards with ``cores // N`` intra-op threads each keep every core busy.
    Shards are the documented ``--shard K/N`` runs (same records, tested equal to one process),
    each logging to ``--out/shard-K-of-N.log``. A failed shard stops the others and is an error
    naming its log; finished frames stay recorded, so ``--resume`` continues.
    """
    n = args.jobs
    threads = max(1, (os.cpu_count() or 1) // n)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    log(f"{n} shard processes, {threads} thread(s) each; logs in {args.out}/shard-K-of-{n}.log")
    procs: list[tuple[int, subprocess.Popen[bytes], Path]] = []
    try:
        for k in range(n):
            log_path = args.out / f"shard-{k}-of-{n}.log"
            cmd = [sys.executable, "-m", JOB, *argv, "--jobs", "1", "--shard", f"{k}/{n}", "--resume"]
            with log_path.open("wb") as fh:
                procs.append((k, subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env), log_path))
        # Poll, so a shard that fails early stops its siblings at once; the bar counts record
        # lines (one per model and run of a frame) as the shards append them.
        per_frame = len(args.loaded) * len(args.runs)
        seen: dict[Path, tuple[int, int]] = {}  # records file -> (bytes read, newlines)
        bar = tqdm(total=args.frames, desc=f"frames ({n} shards)", unit="frame", file=sys.stderr, dynamic_ncols=True)
        failed: tuple[int, int, Path] | None = None
        while failed is None and any(proc.poll() is None for _, proc, _ in procs):
            time.sleep(0.5)
            failed = next(((k, proc.returncode, lp) for k, proc, lp in procs if proc.poll() not in (None, 0)), None)
            for path in args.out.glob("records-*-of-*.jsonl"):
                pos, lines = seen.get(path, (0, 0))
                with path.open("rb") as fh:
                    fh.seek(pos)
                    chunk = fh.read()
                seen[path] = (pos + len(chunk), lines + chunk.count(b"\n"))
            done = min(args.frames, sum(v[1] for v in seen.values()) // per_frame)
            if done > bar.n:
                bar.update(done - bar.n)
        bar.close()
        failed = failed or next(((k, proc.returncode, lp) for k, proc, lp in procs if proc.returncode != 0), None)
        if failed is not None:
            k, code, log_path = failed
            lines = log_path.read_text(errors="replace").strip().splitlines()
            return (
                f"shard {k}/{n} exited with status {code} ({lines[-1] if lines else 'no output'}); see {log_path}, "
                "then rerun the same command with --resume"
            )
    finally:
        for _, proc, _ in procs:
            if proc.poll() is None:
                proc.terminate()
                proc.wait()
    args.resume = True  # the merge joins the run the shards wrote
    return None

