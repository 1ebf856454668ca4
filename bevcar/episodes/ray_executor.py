"""The Ray executor of a suite: episodes in worker processes (a pool of actors, or one fresh
process per episode).

Why a library module: Ray pickles the worker functions by their module name, and a worker
process can import this module, never a job's ``__main__``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import asdict
from typing import Any

import cv2

from bevcar.episodes.episode import run_pair
from bevcar.episodes.spec import EpisodeSpec, known_progress, oracle_refs, ref_key, spec_identity


def _one_core() -> None:
    """Pin a Ray worker's OpenCV thread pool to its one CPU.

    Why: OpenCV starts one thread per core in every process, so N workers on N cores run N x N
    threads that steal each other's cores (raster dilations, connected components, polygon
    fills). Ray already sets OMP_NUM_THREADS to the worker's CPUs, which covers torch and BLAS.
    """
    cv2.setNumThreads(1)


def _ray_pair(spec_dict: dict[str, Any], oracle_progress_m: float | None = None) -> list[dict[str, Any]]:
    _one_core()
    return run_pair(EpisodeSpec(**spec_dict), oracle_progress_m)


class _EpisodeWorker:
    """A Ray actor: one process owning (at most) one libsumo simulation at a time."""

    def __init__(self) -> None:
        _one_core()

    def run(self, spec_dict: dict[str, Any], oracle_progress_m: float | None = None) -> list[dict[str, Any]]:
        return run_pair(EpisodeSpec(**spec_dict), oracle_progress_m)


def ray_map(
    specs: list[EpisodeSpec], workers: int, isolate: bool, refs_m: dict[tuple[Any, ...], float] | None = None
) -> Iterator[tuple[EpisodeSpec, list[dict[str, Any]]]]:
    """Yield (spec, records) as Ray finishes them.

    Default: a pool of ``workers`` actors (separate processes), each running one episode at a
    time, so libsumo's one-simulation-per-process rule holds and the process start-up is paid once
    per worker. ``isolate``: one task per episode in a fresh worker process (``max_calls=1``).
    """
    import ray  # noqa: PLC0415 - Ray (~0.3 s) only when it runs episodes, not for --help

    if isolate:
        task = ray.remote(num_cpus=1, max_calls=1)(_ray_pair)
        refs = {task.remote(asdict(s), known_progress(refs_m, s)): s for s in specs}
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            for ref in ready:
                s = refs.pop(ref)
                yield s, _ray_result(ref, s)
        return
    actor_cls = ray.remote(num_cpus=1)(_EpisodeWorker)
    actors = [actor_cls.remote() for _ in range(max(1, min(workers, len(specs))))]
    refs_m = refs_m if refs_m is not None else {}
    queue = list(specs)
    waiting_oracle = {ref_key(s.scenario, s.seed, s.duration_s) for s in specs if s.perception == "oracle"}
    running: dict[Any, tuple[EpisodeSpec, Any]] = {}

    def take() -> EpisodeSpec | None:
        # the first queued spec that needs no oracle still pending or running: an oracle, a spec
        # whose reference is known, or one whose oracle is not part of this run (run_pair drives it)
        for i, s in enumerate(queue):
            key = ref_key(s.scenario, s.seed, s.duration_s)
            if s.perception == "oracle" or key in refs_m or key not in waiting_oracle:
                return queue.pop(i)
        return queue.pop(0) if queue and not running else None

    def submit(a: Any) -> None:
        s = take()
        if s is not None:
            running[a.run.remote(asdict(s), known_progress(refs_m, s))] = (s, a)
        else:
            idle.append(a)

    idle: list[Any] = []
    for a in actors:
        submit(a)
    while running:
        ready, _ = ray.wait(list(running), num_returns=1)
        for ref in ready:
            s, a = running.pop(ref)
            recs = _ray_result(ref, s)
            if s.perception == "oracle":
                waiting_oracle.discard(ref_key(s.scenario, s.seed, s.duration_s))
                refs_m.update(oracle_refs(recs))
            if recs[-1]["reason"].startswith("worker crashed"):
                a = actor_cls.remote()  # the process died (e.g. a SUMO segfault): replace it
            for b in [a, *idle]:
                idle[:] = [x for x in idle if x is not b]
                submit(b)
            yield s, recs


def _ray_result(ref: Any, spec: EpisodeSpec) -> list[dict[str, Any]]:
    """The records of a finished Ray call, or one failed record when its worker process died."""
    import ray  # noqa: PLC0415 - Ray (~0.3 s) only when it runs episodes, not for --help

    try:
        return ray.get(ref)
    except ray.exceptions.RayError as exc:
        rec = {
            "scenario": spec.scenario, "seed": spec.seed, "perception": spec.perception, "model": spec.model,
            "corruption": spec.corruption, "severity": spec.severity, "condition": spec.condition,
            "cell": spec.label, "horizon_s": spec.duration_s, "spec": spec_identity(spec), "status": "failed", "reason": f"worker crashed: {type(exc).__name__}: {str(exc)[:200]}",
        }
        return [rec]
