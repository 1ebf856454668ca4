"""Closed-loop suites: every scenario x seed, with common random numbers across perception modes.

Usage::

    python -m bevcar.suite scenarios/suites/default.yaml --perception surrogate --corruption night \\
        --severity 3 --seeds 20 --out runs/sur_night [--resume] [--executor ray [--address ADDR]]

Each (scenario, seed) episode runs the BEV planner (:mod:`sim.closedloop.planner`, see
docs/planner.md) on the chosen perception, with the shadow planner on the GT BEV at every step,
and scores it with :mod:`sim.closedloop.recorder`. For non-oracle modes the oracle episode of the
same (scenario, seed) is run too (it is the EP reference and the always-shown oracle row). The
SUMO seed is the episode seed in every mode (common random numbers).

This job assembles the episode: the perception provider (the network,
:class:`bevcar.perception.NetworkProvider`, is built here because it needs torch) and, for a sensor
corruption, one :class:`corruptions.stream.CorruptionStream` per episode seeded with
``--corruption-seed`` (the run's corruption seed, as ``--seed`` of the open-loop sweep; the
corruptions key their draws on frame and scene ids, which hold the episode seed). The environment
passes every rendered frame through the stream before perception. The surrogate has no sensors:
its ``--corruption`` picks the condition it models (night, rain).

Output directory:

* ``episodes.jsonl``: one JSON object per line, appended (and flushed) as each episode ends.
  Schema (stable; the report builder, :mod:`reports.loaders`, reads it):

  - ``scenario`` (str), ``seed`` (int), ``perception`` ("oracle" | "surrogate" | "network"),
    ``model`` (str: "gt", "surrogate:<profile>:<condition>", "<preset>:<weights>"),
    ``corruption`` (str, "none" when clean), ``severity`` (int, 0 when clean), ``condition``
    (day / rain / night), ``backend`` ("sumo" | "highway-env");
  - ``status`` ("ok" | "failed") and ``reason`` ("" when ok; otherwise the SUMO fault /
    exception, e.g. "teleport: ego", "TraCIException: ...");
  - every per-episode metric of :mod:`sim.closedloop.recorder` (``route_completion``,
    ``driving_score``, ``cls``, ``ep``, ``collision``, ``min_ttc_s``, ``phantom_events``,
    ``missed_events``, ``iou_vehicle``, ``iou_vehicle_0-20m`` / ``20-35m`` / ``35-50m``,
    ``iou_corridor``, ``iou_map``, ...: per-episode means of per-frame IoU); NaN is written as null;
  - ``corruption_seed`` (int);
  - ``wall_s`` and ``steps_per_s`` (timing; not part of the summary).

  Written and read with :mod:`bevcar.contract.records` (whole fsynced lines; the torn-line rule).

* ``summary.{md,csv,tex,json}``: one row per (perception, model, corruption, severity) with means
  over ok episodes (:func:`metrics.driving.aggregate`), DS 95 % bootstrap CI and per-km event
  rates; the IoU columns are means over episodes of per-episode means of per-frame IoU.

``--resume`` skips episodes already in ``episodes.jsonl`` (a torn last line is cut and its episode
redone), so a killed suite continues and ends with the same summary. The run folder is locked
(:class:`bevcar.contract.records.RunLock`). A SUMO fault in one episode marks it failed with its
reason and the suite goes on. Bad arguments: one line on stderr, exit code 2.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import ray

from bevcar.contract import records
from bevcar.contract.errors import UsageError, run_cli
from corruptions import get_corruption
from corruptions.stream import CorruptionStream
from metrics.driving import IOU_AGGREGATION, aggregate
from reports.format import Column, Table, to_csv, to_latex, to_markdown
from scenarios import ScenarioError, load_suite, suite_seeds
from sim.closedloop.env import HIGHWAY_PREFIX, SumoDriveEnv
from sim.closedloop.perception import PerceptionProvider, make_provider
from sim.closedloop.planner import Planner, PlannerConfig
from sim.closedloop.recorder import EpisodeRecorder

PROG = "python -m bevcar.suite"

SUMMARY_COLUMNS: tuple[tuple[str, str], ...] = (
    ("perception", "perception"),
    ("model", "model"),
    ("corruption", "corruption"),
    ("severity", "sev"),
    ("ok", "episodes"),
    ("failed", "failed"),
    ("driving_score", "DS"),
    ("route_completion", "RC"),
    ("cls", "CLS-tb"),
    ("ep", "EP"),
    ("success", "SR"),
    ("collision", "collision rate"),
    ("collision_at_fault", "at-fault rate"),
    ("phantom_events_per_km", "phantom/km"),
    ("missed_events_per_km", "missed/km"),
    ("min_ttc_s", "min TTC s"),
    ("iou_vehicle", "IoU veh"),
    ("iou_corridor", "IoU corridor"),
    ("iou_map", "IoU map"),
)
_KEY_FIELDS = ("scenario", "seed", "perception", "model", "corruption", "severity")


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are UsageErrors (one line, exit code 2 through run_cli)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(f"{message} (see --help)")


@dataclass(frozen=True)
class EpisodeSpec:
    """What one episode runs (JSON-serialisable, so it can go to a Ray worker)."""

    scenario: str
    seed: int
    perception: str = "oracle"
    corruption: str = "none"
    severity: int = 0
    condition: str = "day"
    profile: str = "bevcar"
    config: str = "tiny"
    checkpoint: str | None = None
    duration_s: float | None = None
    model: str = ""
    perception_every: int = 1
    corruption_seed: int = 0


def _jsonable(v: Any) -> Any:
    if isinstance(v, float | np.floating):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, tuple | list):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    return v


def make_perception(spec: EpisodeSpec) -> PerceptionProvider:
    """The episode's perception provider."""
    if spec.perception == "network":
        # torch is loaded only for network episodes (oracle / surrogate suites stay torch-free)
        from bevcar.perception import NetworkProvider

        return NetworkProvider(spec.config, spec.checkpoint, condition=spec.condition)
    if spec.perception == "surrogate":
        return make_provider("surrogate", condition=spec.condition, profile=spec.profile)
    return make_provider(spec.perception)


def make_corruption(spec: EpisodeSpec, provider: PerceptionProvider) -> CorruptionStream | None:
    """The episode's corruption stream (sensor-based perception only; None when clean)."""
    if spec.corruption == "none" or not provider.needs_sensors:
        return None
    return CorruptionStream(get_corruption(spec.corruption), int(spec.severity), seed=int(spec.corruption_seed))


def run_episode(
    spec: EpisodeSpec,
    *,
    provider: Any = None,
    planner_config: Any = None,
    oracle_progress_m: float | None = None,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """Run one closed-loop episode; returns its record (status ok or failed, never raises on SUMO faults)."""
    rec: dict[str, Any] = {
        "scenario": spec.scenario,
        "seed": int(spec.seed),
        "perception": spec.perception,
        "model": spec.model,
        "corruption": spec.corruption,
        "severity": int(spec.severity),
        "corruption_seed": int(spec.corruption_seed),
        "condition": spec.condition,
        "backend": "highway-env" if spec.scenario.startswith(HIGHWAY_PREFIX) else "sumo",
        "status": "ok",
        "reason": "",
    }
    t_start = time.perf_counter()
    env = None
    steps = 0
    try:
        perception = provider if provider is not None else make_perception(spec)
        env = SumoDriveEnv(
            spec.scenario,
            perception=perception,
            corruption=make_corruption(spec, perception),
            action="curvature",
            duration_s=spec.duration_s,
            perception_every=spec.perception_every,
        )
        rec["model"] = env.provider.model
        obs, info = env.reset(seed=int(spec.seed))
        cfg = planner_config or PlannerConfig()
        planner, shadow = Planner(cfg, env.ego_T_ref), Planner(cfg, env.ego_T_ref)
        oracle_mode = env.provider.name == "oracle"
        recorder = EpisodeRecorder(env.route_len_m, env.dt_s, perfect_perception=oracle_mode, ego_T_ref=env.ego_T_ref)
        end_reason = ""
        limit = max_steps if max_steps is not None else 10**7
        while steps < limit:
            rv = env.route_view()
            v = env.state.ego.speed_mps
            plan = planner.plan(env.probs, rv, v, env.dt_s)
            plan_orc = plan if oracle_mode else shadow.plan(env.target.stack(), rv, v, env.dt_s)
            recorder.record(env.step_record(plan, plan_orc, rv))
            obs, _, term, trunc, info = env.step(env.action_from(plan.accel_mps2, plan.curvature_1pm))
            steps += 1
            fault = _sumo_fault(env)
            if fault:
                rec["status"], rec["reason"] = "failed", fault
                break
            if term or trunc:
                end_reason = info["end_reason"]
                if env.state.collisions:
                    recorder.collisions.append((float(env.state.time_s), env.state.collisions[0]))
                break
        else:
            end_reason = "max_steps"
        if rec["status"] == "ok":
            rec.update(recorder.finish(end_reason, info["red_light_violations"], oracle_progress_m if not oracle_mode else None))
    except Exception as exc:  # noqa: BLE001 - a SUMO fault (or any episode error) must not stop the suite
        rec["status"], rec["reason"] = "failed", f"{type(exc).__name__}: {exc}"[:300]
    finally:
        if env is not None:
            try:
                env.close()
            except Exception as exc:  # noqa: BLE001 - a broken libsumo must not stop the suite
                if rec["status"] == "ok":
                    rec["status"], rec["reason"] = "failed", f"close: {type(exc).__name__}: {exc}"[:300]
    wall = time.perf_counter() - t_start
    rec["wall_s"] = wall
    rec["steps_per_s"] = steps / wall if wall > 0 else math.nan
    return _jsonable(rec)


def _sumo_fault(env: Any) -> str:
    """'teleport: ego' when SUMO teleported the ego this step, else '' (see SumoWorld.fault_text)."""
    return env.world.fault_text() if env.is_sumo else ""


def run_pair(spec: EpisodeSpec, duration_s: float | None = None) -> list[dict[str, Any]]:
    """The episode and, for non-oracle modes, its oracle reference run first (same seed)."""
    out = []
    oracle_progress = None
    if spec.perception != "oracle":
        o = run_episode(replace(spec, perception="oracle", corruption="none", severity=0, model=""))
        out.append(o)
        if o["status"] == "ok":
            oracle_progress = o["progress_m"]
    out.append(run_episode(spec, oracle_progress_m=oracle_progress))
    return out


def _ray_pair(spec_dict: dict[str, Any]) -> list[dict[str, Any]]:
    return run_pair(EpisodeSpec(**spec_dict))


class _EpisodeWorker:
    """A Ray actor: one process owning (at most) one libsumo simulation at a time."""

    def run(self, spec_dict: dict[str, Any]) -> list[dict[str, Any]]:
        return run_pair(EpisodeSpec(**spec_dict))


def _ray_map(specs: list[EpisodeSpec], workers: int, isolate: bool) -> Iterator[tuple[EpisodeSpec, list[dict[str, Any]]]]:
    """Yield (spec, records) as Ray finishes them.

    Default: a pool of ``workers`` actors (separate processes), each running one episode at a
    time, so libsumo's one-simulation-per-process rule holds and the process start-up is paid once
    per worker. ``isolate``: one task per episode in a fresh worker process (``max_calls=1``).
    """
    if isolate:
        task = ray.remote(num_cpus=1, max_calls=1)(_ray_pair)
        refs = {task.remote(asdict(s)): s for s in specs}
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            for ref in ready:
                s = refs.pop(ref)
                yield s, _ray_result(ref, s)
        return
    actor_cls = ray.remote(num_cpus=1)(_EpisodeWorker)
    actors = [actor_cls.remote() for _ in range(max(1, min(workers, len(specs))))]
    queue = list(specs)
    running: dict[Any, tuple[EpisodeSpec, Any]] = {}
    for a in actors:
        if queue:
            s = queue.pop(0)
            running[a.run.remote(asdict(s))] = (s, a)
    while running:
        ready, _ = ray.wait(list(running), num_returns=1)
        for ref in ready:
            s, a = running.pop(ref)
            recs = _ray_result(ref, s)
            if recs[-1]["reason"].startswith("worker crashed"):
                a = actor_cls.remote()  # the process died (e.g. a SUMO segfault): replace it
            if queue:
                nxt = queue.pop(0)
                running[a.run.remote(asdict(nxt))] = (nxt, a)
            yield s, recs


def _ray_result(ref: Any, spec: EpisodeSpec) -> list[dict[str, Any]]:
    """The records of a finished Ray call, or one failed record when its worker process died."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayError as exc:
        rec = {
            "scenario": spec.scenario, "seed": spec.seed, "perception": spec.perception, "model": spec.model,
            "corruption": spec.corruption, "severity": spec.severity, "condition": spec.condition,
            "status": "failed", "reason": f"worker crashed: {type(exc).__name__}: {str(exc)[:200]}",
        }
        return [rec]


# --- suite driver ------------------------------------------------------------------------------


def episode_key(rec: dict[str, Any]) -> tuple[Any, ...]:
    return tuple(rec.get(k) for k in _KEY_FIELDS)


def summarize(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (perception, model, corruption, severity), oracle first; deterministic."""
    latest: dict[tuple[Any, ...], dict[str, Any]] = {}
    for r in records:
        latest[episode_key(r)] = r
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in latest.values():
        groups.setdefault((r["perception"], r["model"], r["corruption"], r["severity"]), []).append(r)
    order = {"oracle": 0, "surrogate": 1, "network": 2}
    rows = []
    for key in sorted(groups, key=lambda k: (order.get(k[0], 9), str(k[1]), str(k[2]), k[3])):
        eps = sorted(groups[key], key=lambda r: (r["scenario"], r["seed"]))
        row = {"perception": key[0], "model": key[1], "corruption": key[2], "severity": key[3]}
        row.update(aggregate(eps))
        rows.append(_jsonable(row))
    return rows


def write_summary(rows: list[dict[str, Any]], out_dir: Path) -> str:
    """Write summary.{md,csv,tex,json}; returns the Markdown table."""
    cols = [Column(k, h) for k, h in SUMMARY_COLUMNS]
    caption = f"Closed-loop suite summary (means over ok episodes; {IOU_AGGREGATION})"
    table = Table(cols, rows, caption=caption, label="tab:closed-loop", decimals=2)
    md = to_markdown(table)
    (out_dir / "summary.md").write_text(md + "\n")
    (out_dir / "summary.csv").write_text(to_csv(table))
    (out_dir / "summary.tex").write_text(to_latex(table) + "\n")
    (out_dir / "summary.json").write_text(json.dumps(rows, indent=1, sort_keys=True) + "\n")
    return md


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
) -> list[dict[str, Any]]:
    """Run every spec (skipping done ones with ``resume``), append records, write the summary."""
    out_dir.mkdir(parents=True, exist_ok=True)
    with records.RunLock(out_dir):
        path = out_dir / "episodes.jsonl"
        if path.exists() and not resume:
            path.unlink()
        records.repair(path)  # a torn last line from a kill: its episode is redone
        done = {episode_key(r) for r in records.read(path).records}

        def todo(spec: EpisodeSpec) -> bool:
            want = (spec.scenario, spec.seed, spec.perception, spec.corruption, spec.severity)
            return not any((k[0], k[1], k[2], k[4], k[5]) == want for k in done)

        pending = [s for s in specs if todo(s)]
        log(f"{len(specs) - len(pending)} episodes done, {len(pending)} to run ({executor})")
        if executor == "ray":
            ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False, logging_level="warning", ignore_reinit_error=True)
            try:
                for spec, recs in _ray_map(pending, workers, isolate):
                    records.append(path, recs)
                    log(f"{spec.scenario} seed {spec.seed}: {recs[-1]['status']} {recs[-1].get('end_reason', recs[-1]['reason'])}")
            finally:
                ray.shutdown()
        else:
            for spec in pending:
                recs = run_pair(spec)
                records.append(path, recs)
                last = recs[-1]
                log(f"{spec.scenario} seed {spec.seed} {spec.perception}: {last['status']} {last.get('end_reason', '') or last['reason']} DS={last.get('driving_score')}")
        rows = summarize(records.read(path).records)
        md = write_summary(rows, out_dir)
    log(md)
    return rows


def build_specs(args: argparse.Namespace) -> list[EpisodeSpec]:
    """The suite's episodes from the parsed command line (raises UsageError on bad input)."""
    try:
        scns = load_suite(args.suite)
        seeds = list(range(args.seeds)) if args.seeds is not None else suite_seeds(args.suite)
    except (ScenarioError, OSError) as exc:
        raise UsageError(f"bad suite {args.suite!r}: {exc}") from None
    corruption = args.corruption or "none"
    severity = int(args.severity) if corruption != "none" else 0
    condition = "day"
    if args.perception == "surrogate" and corruption != "none":
        cmap = {"night": "night", "low_light": "night", "rain": "rain", "night_rain": "night", "night+rain": "night"}
        if corruption not in cmap:
            raise UsageError(f"the surrogate models day/rain/night only; --corruption {corruption!r} needs --perception network")
        condition = cmap[corruption]
    if args.perception == "network" and corruption != "none":
        try:
            get_corruption(corruption)
        except (KeyError, ValueError) as exc:
            raise UsageError(f"unknown corruption {corruption!r}: {exc}") from None
    if args.perception == "oracle":
        corruption, severity = "none", 0
    names = [s.name for s in scns]
    return [
        EpisodeSpec(
            n, int(seed), args.perception, corruption, severity, condition, args.profile, args.model,
            args.checkpoint, args.duration_s, perception_every=args.perception_every,
            corruption_seed=args.corruption_seed,
        )
        for n in names
        for seed in seeds
    ]


def _parser() -> _Parser:
    ap = _Parser(prog=PROG, description="Run a closed-loop suite (see module docstring).")
    ap.add_argument("suite", help="suite YAML path or name in scenarios/suites/")
    ap.add_argument("--perception", default="oracle")
    ap.add_argument("--corruption", default=None)
    ap.add_argument("--severity", type=int, default=3)
    ap.add_argument("--corruption-seed", type=int, default=0, help="seed of the sensor corruptions (the run's corruption seed)")
    ap.add_argument("--seeds", type=int, default=None, help="run seeds 0..N-1 (default: the suite's seeds)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--executor", default="inproc")
    ap.add_argument("--address", default=None)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--isolate", action="store_true", help="ray: a fresh worker process per episode (max_calls=1)")
    ap.add_argument("--model", default="tiny", help="BEVCar preset for --perception network")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--profile", default="bevcar", help="surrogate profile: bevcar | camera-only")
    ap.add_argument("--duration-s", type=float, default=None, help="cap every scenario's duration (CI / smoke runs)")
    ap.add_argument("--perception-every", type=int, default=1, help="perceive every k-th step and hold (5 = 2 Hz keyframes)")
    return ap


def _check(args: argparse.Namespace) -> None:
    """Option values that argparse cannot check (raises UsageError naming the option)."""
    if args.perception not in ("oracle", "surrogate", "network"):
        raise UsageError(f"unknown perception {args.perception!r}; use oracle, surrogate or network")
    if args.executor not in ("inproc", "ray"):
        raise UsageError(f"unknown executor {args.executor!r}; use inproc or ray")
    if args.perception_every < 1:
        raise UsageError("--perception-every must be >= 1")
    if args.seeds is not None and args.seeds < 1:
        raise UsageError("--seeds must be >= 1")
    if not 1 <= args.severity <= 5:
        raise UsageError("--severity must be in 1..5")
    if args.corruption_seed < 0:
        raise UsageError("--corruption-seed must be >= 0")
    if args.profile not in ("bevcar", "camera-only"):
        raise UsageError(f"unknown surrogate profile {args.profile!r}")
    if args.checkpoint and not Path(args.checkpoint).is_file():
        raise UsageError(f"checkpoint not found: {args.checkpoint}")


def main(argv: list[str] | None = None) -> int:
    """Entry point: bad input is one line on stderr and exit code 2."""

    def body() -> int:
        try:
            args = _parser().parse_args(argv)
        except SystemExit as exc:  # --help
            return int(exc.code or 0)
        _check(args)
        specs = build_specs(args)
        run_suite(specs, Path(args.out), resume=args.resume, executor=args.executor, address=args.address, workers=args.workers, isolate=args.isolate)
        return 0

    return run_cli(PROG, body)


if __name__ == "__main__":
    raise SystemExit(main())
