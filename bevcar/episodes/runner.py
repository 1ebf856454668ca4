"""Run a suite's episodes into its folder: the resume check, the executor (in process or Ray),
the records and snapshots as each episode ends, and the summary at the end.

Why one function for every caller: the job, the benchmarks and the tests must get the same
records, resume rules and summary from the same episode list.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from bevcontract import records
from bevcontract.errors import UsageError
from bevcar.episodes.episode import SNAPSHOTS_KEY, run_pair
from bevcar.episodes.perception import write_models
from bevcar.episodes.ray_executor import ray_map
from bevcar.episodes.spec import EpisodeSpec, episode_key, known_progress, oracle_refs, oracle_spec, spec_identity, spec_key
from bevcar.episodes.summary import summarize, write_by_scenario, write_summary
from sim.closedloop.snapshots import save_snapshots

#: The job that owns a suite's --out (records.RUN_FILE).
JOB = "bevcar.suite"


#: Folder of a suite run with the snapshot files of its recorded episodes.
SNAPSHOT_DIR = "episode_frames"


def snapshot_path(out_dir: Path, rec: dict[str, Any]) -> Path:
    """Where a recorded episode's snapshots go: one file per (cell, scenario, seed)."""
    cell = "".join(c if c.isalnum() or c in "-_.@" else "_" for c in str(rec.get("cell", "cell")))[:120]
    scenario = Path(str(rec.get("scenario", "scenario"))).stem[:80]
    return out_dir / SNAPSHOT_DIR / f"{cell}__{scenario}__seed{int(rec.get('seed', 0))}.npz"


def _store(path: Path, out_dir: Path, recs: list[dict[str, Any]]) -> None:
    """Append an episode's records; its snapshot arrays, if any, go to their own file first."""
    for r in recs:
        arrays = r.pop(SNAPSHOTS_KEY, None)
        if arrays is not None:
            save_snapshots(snapshot_path(out_dir, r), arrays, {k: r.get(k) for k in SNAPSHOT_FIELDS})
    records.append(path, recs)


#: Record fields stored beside the snapshots (what the report's strip says about the episode).
SNAPSHOT_FIELDS: tuple[str, ...] = (
    "scenario", "seed", "perception", "model", "corruption", "severity", "condition", "cell", "status",
    "driving_score", "collision", "collision_kind", "phantom_events", "missed_events", "end_reason", "route_completion",
)


def with_snapshots(specs: list[EpisodeSpec]) -> list[EpisodeSpec]:
    """The specs with the first episode of each cell asked to take snapshots."""
    seen: set[str] = set()
    out = []
    for s in specs:
        first = s.label not in seen
        seen.add(s.label)
        out.append(replace(s, snapshots=True) if first else s)
    return out


def check_resumable(existing: list[dict[str, Any]], specs: list[EpisodeSpec], out_dir: Path) -> None:
    """Refuse to resume into records that this command would not have written: an episode outside
    its episode set, or one run with other settings (another --duration-s, severity, model, ...)."""
    expected = {spec_key(s): s for s in specs}
    for s in specs:
        if s.perception != "oracle":
            expected.setdefault(spec_key(oracle_spec(s)), oracle_spec(s))
    for r in existing:
        key = episode_key(r)
        spec = expected.get(key)
        if spec is None:
            raise UsageError(
                f"--resume: {str(out_dir)!r} holds episode {key[0]} {key[1]} seed {key[2]}, which this command does "
                "not run; resume with the run's suite, --cells and --seeds, or choose another --out"
            )
        mine = spec_identity(spec)
        recorded = r.get("spec") or {  # records of older versions: what they hold
            k: r[f] for k, f in (("duration_s", "horizon_s"), ("severity", "severity"), ("corruption", "corruption")) if f in r
        }
        diff = sorted(k for k in recorded if recorded.get(k) != mine.get(k))
        if diff:
            raise UsageError(
                f"--resume: episode {key[0]} {key[1]} seed {key[2]} in {str(out_dir)!r} was run with other {diff} "
                f"({', '.join(f'{k}={recorded.get(k)!r}' for k in diff)}); resume with the run's options, or choose another --out"
            )


def run_suite(
    specs: list[EpisodeSpec],
    out_dir: Path,
    *,
    resume: bool = False,
    executor: str = "inproc",
    address: str | None = None,
    workers: int = 2,
    isolate: bool = False,
    log: Any = print,
    references_m: dict[tuple[Any, ...], float] | None = None,
) -> list[dict[str, Any]]:
    """Run every spec (skipping done ones with ``resume``), append records, write the summary.

    ``references_m``: known oracle progress per (scenario, seed, horizon) (benchmarks time the
    non-oracle episodes alone with it); the run's own oracle records add to it.

    Every cell of a (scenario, seed) reuses the progress of its oracle episode as the EP reference
    instead of driving the oracle again: specs run in order (a sweep lists each seed's oracle
    episodes before its other cells), and the Ray pool holds back a spec whose oracle is still
    queued or running. A non-oracle spec whose oracle is not in the run drives its own first
    (:func:`run_pair`).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    with records.RunLock(out_dir):
        records.check_owner(out_dir, JOB)
        path = out_dir / "episodes.jsonl"
        if path.exists() and not resume:
            if records.read(path).records:
                raise UsageError(
                    f"--out {str(out_dir)!r} already holds a suite run ({path.name}); pass --resume to continue it, "
                    "or choose another --out"
                )
            path.unlink()  # an empty file: a run killed before its first episode
        records.repair(path)  # a torn last line from a kill: its episode is redone
        existing = records.read(path).records
        check_resumable(existing, specs, out_dir)
        records.write_json_atomic(out_dir / records.RUN_FILE, {"job": JOB, "format": 1})
        write_models(specs, out_dir)
        done = {episode_key(r) for r in existing}
        refs = {**(references_m or {}), **oracle_refs(existing)}
        pending = [s for s in with_snapshots(specs) if spec_key(s) not in done]
        log(f"{len(specs) - len(pending)} episodes done, {len(pending)} to run ({executor})")
        if executor == "ray":
            import ray  # noqa: PLC0415 - Ray (~0.3 s) only when it runs episodes, not for --help

            ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False, logging_level="warning", ignore_reinit_error=True)
            try:
                for spec, recs in ray_map(pending, workers, isolate, refs):
                    _store(path, out_dir, recs)
                    refs.update(oracle_refs(recs))
                    _log_episode(log, spec, recs[-1])
            finally:
                ray.shutdown()
        else:
            for spec in pending:
                recs = run_pair(spec, known_progress(refs, spec))
                _store(path, out_dir, recs)
                refs.update(oracle_refs(recs))
                _log_episode(log, spec, recs[-1])
        recs = records.read(path).records
        rows = summarize(recs)
        md = write_summary(rows, out_dir)
        write_by_scenario(recs, out_dir)
    log(md)
    return rows


def _log_episode(log: Any, spec: EpisodeSpec, last: dict[str, Any]) -> None:
    ds = last.get("driving_score")
    log(f"{spec.label} {spec.scenario} seed {spec.seed}: {last['status']} {last.get('end_reason', '') or last['reason']} DS={'-' if ds is None else f'{ds:.1f}'}")
