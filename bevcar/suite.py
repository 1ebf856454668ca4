"""Closed-loop suites: every scenario x seed, with common random numbers across perception modes.

Usage::

    python -m bevcar.suite scenarios/suites/default.yaml --perception surrogate --corruption night \\
        --severity 3 --seeds 20 --out runs/sur_night [--resume] [--executor ray [--address ADDR]]
    python -m bevcar.suite sweep --out runs/sweep --executor ray --workers 2 --resume [--cells a,b]

A **sweep** suite (one with ``cells``, e.g. ``scenarios/suites/sweep.yaml``) runs every cell
(a perception setting: oracle, a surrogate profile with a ``vehicle_error`` / ``map_error`` dose,
a ``measured:*`` profile, the network) on every (scenario, seed), seed-major, so a sweep stopped
early holds about as many episodes in every cell. Each (scenario, seed) drives its oracle once,
the EP reference of all cells. Besides ``summary.*`` it writes ``dose_response.{md,csv,tex}``,
``cell_correlations.{md,csv,tex,json}`` and ``driving_vs_iou.png`` (docs/metrics.md). With
``--executor ray --address ADDR`` (``auto``, or ``ray://HEAD:10001``) the episodes go to an
existing Ray cluster instead of a local one.

Each (scenario, seed) episode runs the BEV planner (:mod:`sim.closedloop.planner`, see
docs/planner.md) on the chosen perception, with the shadow planner on the GT BEV at every step,
and scores it with :mod:`sim.closedloop.recorder`. For non-oracle modes the oracle episode of the
same (scenario, seed) is run too (it is the EP reference and the always-shown oracle row). The
SUMO seed is the episode seed in every mode (common random numbers).

This job assembles the episode: the perception provider (the network,
any model spec, loaded here by :func:`bevcar.models.registry.load` because a preset needs torch,
and wrapped in :class:`sim.closedloop.perception.ModelProvider`) and, for a sensor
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

  Written and read with :mod:`bevcontract.records` (whole fsynced lines; the torn-line rule).

* ``summary.{md,csv,tex,json}``: one row per (perception, model, corruption, severity) with means
  over ok episodes (:func:`metrics.driving.aggregate`), DS 95 % bootstrap CI and per-km event
  rates; the IoU columns are means over episodes of per-episode means of per-frame IoU. The
  ``paired_*`` columns compare each cell with its reference cell, the run's oracle, over their
  common (scenario, seed) pairs, and say how many episodes would resolve a DS difference or a
  collision-rate ratio (:mod:`metrics.power`).

``--resume`` skips episodes already in ``episodes.jsonl`` (a torn last line is cut and its episode
redone), so a killed suite continues and ends with the same summary. The run folder is locked
(:class:`bevcontract.records.RunLock`). A SUMO fault in one episode marks it failed with its
reason and the suite goes on; at the end the job names the failed episodes on stderr and exits 1.
Bad arguments (no seeds, an unknown scenario, profile, cell key or corruption): one line on
stderr, exit code 2, before any episode runs.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from bevcontract import records
from bevcontract.errors import BoundaryError, UsageError, check_jobs, check_out_folder, run_cli
from corruptions import get_corruption
from corruptions.stream import CorruptionStream
from metrics.driving import IOU_AGGREGATION, IOU_DATASET_AGGREGATION, aggregate, cell_correlations
from metrics.power import PAIRED_NOTE, TARGET_DS, TARGET_RATIO, against_reference, paired_text
from reports.format import Column, Table, to_csv, to_latex, to_markdown
from reports.tables import PAIRED_COLUMNS, cell_correlation_table, dose_response_table, paired_column, write_table
from scenarios import SCENARIO_DIR, SUITE_DIR, ScenarioError, load_suite, suite_seeds
from sim.closedloop.env import HIGHWAY_PREFIX, SumoDriveEnv
from bevcar.frames import DEFAULT_RENDER_HW, EvalFrames, eval_frames
from bevcar.models import registry
from bevcar.models.registry import CheckedModel, parse_model_args
from sim.closedloop.perception import ModelProvider, PerceptionProvider, make_provider
from sim.closedloop.planner import PlannerConfig
from sim.closedloop.rollout import play
from sim.closedloop.snapshots import save_snapshots
from sim.closedloop.surrogate import SurrogatePEM
from sim.closedloop.surrogate.profiles import resolve_profile

PROG = "python -m bevcar.suite"
#: The job that owns a suite's --out (records.RUN_FILE).
JOB = "bevcar.suite"

SUMMARY_COLUMNS: tuple[tuple[str, str], ...] = (
    ("cell", "cell"),
    ("model", "model"),
    ("ok", "episodes"),
    ("failed", "failed"),
    ("driving_score_txt", "DS [95% CI]"),
    ("route_completion_txt", "RC [95% CI]"),
    ("success_txt", "SR [95% CI]"),
    ("collisions_per_1000km_txt", "coll./1000 km [95% CI]"),
    ("at_fault_per_1000km_txt", "at-fault/1000 km [95% CI]"),
    ("phantom_per_km_txt", "phantom/km [95% CI]"),
    ("missed_per_km_txt", "missed/km [95% CI]"),
    ("distance_km", "km"),
    ("iou_vehicle", "IoU veh"),
    ("iou_vehicle_dataset", "IoU veh (dataset)"),
    ("iou_corridor", "IoU corridor"),
    ("iou_drivable", "IoU drivable"),
    ("iou_map", "IoU map"),
    *PAIRED_COLUMNS,  # against the reference cell (the run's oracle), metrics.power
)
#: (key, decimals, scale) of the "value [low, high]" text columns of the summary.
CI_TEXT: tuple[tuple[str, int, float], ...] = (
    ("driving_score", 1, 1.0), ("route_completion", 1, 1.0), ("success", 1, 100.0),
    ("collisions_per_1000km", 0, 1.0), ("at_fault_per_1000km", 0, 1.0), ("phantom_per_km", 2, 1.0), ("missed_per_km", 2, 1.0),
)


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
    cell: str = ""
    profiles_file: str | None = None
    vehicle_error: float = 1.0
    map_error: float = 1.0
    iou_every: int = 1
    #: factory arguments of a plug-in model (``--model-arg`` / a cell's ``model_args``), sorted pairs
    model_args: tuple[tuple[str, Any], ...] = ()
    #: take snapshots for the report's episode strip (sim.closedloop.snapshots); set by the suite
    #: on the first episode of each cell, not part of what the episode is (spec_identity)
    snapshots: bool = False

    @property
    def label(self) -> str:
        """The cell this episode belongs to (the name a sweep gives it, else one built from the spec)."""
        return self.cell or cell_label(self)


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


def cell_label(spec: EpisodeSpec) -> str:
    """A readable cell name for a spec without one (``surrogate:bevcar:night``, ``oracle``, ...)."""
    if spec.perception == "oracle":
        return "oracle"
    if spec.perception == "network":
        base = f"network:{spec.config}"
    else:
        base = f"surrogate:{spec.profile}:{spec.condition}"
    if spec.corruption != "none":
        base += f":{spec.corruption}@{spec.severity}"
    return base + degrade_tag(spec.vehicle_error, spec.map_error)


def degrade_tag(vehicle_error: float, map_error: float) -> str:
    """``:veh1.5`` / ``:map2`` suffix of a degraded surrogate ('' at the fitted profile)."""
    tag = ""
    if vehicle_error != 1.0:
        tag += f":veh{vehicle_error:g}"
    if map_error != 1.0:
        tag += f":map{map_error:g}"
    return tag


def degrade_params(params: dict[str, Any], vehicle_error: float = 1.0, map_error: float = 1.0) -> dict[str, Any]:
    """A fitted surrogate profile scaled along one quality axis at a time (the sweep's dose).

    Why on top of a fitted profile: the dose-response needs perception quality graded from near
    perfect to poor while keeping the error *kind* the fit found. ``vehicle_error`` multiplies
    every vehicle error process (blob miss rates via ``miss_scale``, boundary shift
    ``shift_cells``, false-positive rate ``fp_rate``, and in measured profiles the phantom rates,
    the blob growth and the uncovered share of found cars): 0 is perfect vehicles, 1 the fitted
    profile. ``map_error`` divides the map reach (``map_scale``) and multiplies the divider
    offset probability: 1 is the fitted profile; at 3 the perceived drivable area ends about
    15 m ahead, inside the planner's 20 m drivable check.
    """
    if vehicle_error < 0 or map_error <= 0:
        raise UsageError(f"degradation needs vehicle_error >= 0 and map_error > 0, got {vehicle_error}, {map_error}")
    p = dict(params)
    if vehicle_error != 1.0:
        p["miss_scale"] = float(p.get("miss_scale", 1.0)) * vehicle_error
        p["shift_cells"] = [float(x) * vehicle_error for x in p["shift_cells"]]
        p["fp_rate"] = float(p["fp_rate"]) * vehicle_error
        if "phantoms" in p:  # measured profiles: phantom rates and the spill of kept blobs
            ph = dict(p["phantoms"])
            ph["per_frame_rings"] = [float(x) * vehicle_error for x in ph["per_frame_rings"]]
            p["phantoms"] = ph
        if "grow_cells" in p:
            p["grow_cells"] = float(p["grow_cells"]) * vehicle_error
        if "cover" in p:  # the uncovered share of found cars scales like the other errors
            p["cover"] = [min(1.0, 1.0 - (1.0 - float(c)) * vehicle_error) for c in p["cover"]]
    if map_error != 1.0:
        p["map_scale"] = float(p.get("map_scale", 1.0)) / map_error
        p["line_shift_prob"] = min(1.0, float(p["line_shift_prob"]) * map_error)
    return p


def make_perception(spec: EpisodeSpec) -> PerceptionProvider:
    """The episode's perception provider (a degraded surrogate carries the dose in its model name)."""
    if spec.perception == "network":
        model = network_model(spec.config, spec.checkpoint, tuple(tuple(kv) for kv in spec.model_args))
        return ModelProvider(model, condition=spec.condition, label=model_label(model))
    if spec.perception == "surrogate":
        prov = make_provider("surrogate", condition=spec.condition, profile=spec.profile, profiles=spec.profiles_file)
        if spec.vehicle_error != 1.0 or spec.map_error != 1.0:
            prov.pem = SurrogatePEM(degrade_params(prov.pem.p, spec.vehicle_error, spec.map_error))
            prov.model += degrade_tag(spec.vehicle_error, spec.map_error)
        return prov
    return make_provider(spec.perception)


@functools.lru_cache(maxsize=4)
def network_model(spec: str, checkpoint: str | None, model_args: tuple[tuple[str, Any], ...]) -> CheckedModel:
    """The model of network episodes, loaded once per process (each episode resets it)."""
    return registry.load(spec, dict(model_args), checkpoint=checkpoint)


def model_label(model: CheckedModel) -> str:
    """The model's name in episode records: ``preset:weights-file`` for a preset (as records have
    always said), the model's own name for a plug-in."""
    prov = model.provenance
    if prov.get("kind") == "preset":
        return f"{model.name}:{prov.get('weights') or 'untrained-seed0'}"
    return model.name


def check_network_model(spec: EpisodeSpec) -> None:
    """Load a network cell's model and run it on one simulated frame before any episode: a model
    that cannot be loaded, lacks the planner's channels or breaks the output contract is refused
    as one line (exit 2), not found out episode by episode."""
    model = network_model(spec.config, spec.checkpoint, tuple(tuple(kv) for kv in spec.model_args))
    model.check_planner_channels()
    hw = tuple(model.needs.image_hw) if model.needs.image_hw else DEFAULT_RENDER_HW
    frame, _ = next(iter(eval_frames(EvalFrames(data="sim", frames=1, seed=0, scenarios=("urban_grid",)), hw)))  # type: ignore[arg-type]
    model.predict([frame])
    model.reset(0)


def write_models(specs: list[EpisodeSpec], out_dir: Path) -> None:
    """``models.json``: the provenance (spec, module, version, factory arguments, sha256s) of every
    network cell's model, keyed by its label in the episode records; the loaded weights printed."""
    models: dict[str, Any] = {}
    for s in specs:
        if s.perception == "network":
            model = network_model(s.config, s.checkpoint, tuple(tuple(kv) for kv in s.model_args))
            if model_label(model) not in models:
                print(model.weights_line)
            models[model_label(model)] = model.provenance
    if models:
        tmp = out_dir / "models.json.tmp"
        tmp.write_text(json.dumps(models, indent=1, sort_keys=True, default=str) + "\n")
        tmp.replace(out_dir / "models.json")


def make_corruption(spec: EpisodeSpec, provider: PerceptionProvider) -> CorruptionStream | None:
    """The episode's corruption stream (sensor-based perception only; None when clean)."""
    if spec.corruption == "none" or not provider.needs_sensors:
        return None
    return CorruptionStream(get_corruption(spec.corruption), int(spec.severity), seed=int(spec.corruption_seed))


def run_episode(
    spec: EpisodeSpec,
    *,
    provider: Any = None,
    planner_config: PlannerConfig | None = None,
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
        "cell": spec.label,
        "horizon_s": spec.duration_s,
        "spec": spec_identity(spec),
        "backend": "highway-env" if spec.scenario.startswith(HIGHWAY_PREFIX) else "sumo",
        "status": "ok",
        "reason": "",
    }
    t_start = time.perf_counter()
    env = None
    result = None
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
            iou_every=spec.iou_every,
        )
        rec["model"] = env.provider.model
        result = play(env, int(spec.seed), planner_config=planner_config, oracle_progress_m=oracle_progress_m,
                      max_steps=max_steps, snapshots=spec.snapshots)  # fmt: skip
        steps = result.steps
        if result.fault:
            rec["status"], rec["reason"] = "failed", result.fault
        else:
            rec.update(result.metrics)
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
    out = _jsonable(rec)
    if result is not None and result.snapshots is not None and rec["status"] == "ok":
        out[SNAPSHOTS_KEY] = result.snapshots  # arrays: run_suite writes them apart from the record
    return out


#: Key of an episode result that carries its snapshot arrays (never written to episodes.jsonl).
SNAPSHOTS_KEY = "_snapshots"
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


def spec_identity(spec: EpisodeSpec) -> dict[str, Any]:
    """Everything an episode was run with, as stored in its record (compared on --resume); taking
    snapshots changes nothing about the episode, so it is left out."""
    ident = _jsonable(asdict(spec))
    ident.pop("snapshots", None)
    return ident  # type: ignore[no-any-return]


def check_resumable(existing: list[dict[str, Any]], specs: list[EpisodeSpec], out_dir: Path) -> None:
    """Refuse to resume into records that this command would not have written: an episode outside
    its episode set, or one run with other settings (another --duration-s, severity, model, ...)."""
    expected = {_spec_key(s): s for s in specs}
    for s in specs:
        if s.perception != "oracle":
            expected.setdefault(_spec_key(oracle_spec(s)), oracle_spec(s))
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


def oracle_spec(spec: EpisodeSpec) -> EpisodeSpec:
    """The oracle reference episode of ``spec`` (same scenario, seed and horizon)."""
    return EpisodeSpec(spec.scenario, spec.seed, "oracle", duration_s=spec.duration_s, iou_every=spec.iou_every)


def run_pair(spec: EpisodeSpec, oracle_progress_m: float | None = None) -> list[dict[str, Any]]:
    """The episode and, for non-oracle modes without a known reference, its oracle run first.

    ``oracle_progress_m``: the progress of the oracle episode of the same (scenario, seed) when
    it already ran (a sweep runs it once for all its cells).
    """
    out = []
    if spec.perception != "oracle" and oracle_progress_m is None:
        o = run_episode(oracle_spec(spec))
        out.append(o)
        if o["status"] == "ok":
            oracle_progress_m = o["progress_m"]
    out.append(run_episode(spec, oracle_progress_m=oracle_progress_m if spec.perception != "oracle" else None))
    return out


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


def _ray_map(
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
        refs = {task.remote(asdict(s), _ref(refs_m, s)): s for s in specs}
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
    waiting_oracle = {_ref_key(s.scenario, s.seed, s.duration_s) for s in specs if s.perception == "oracle"}
    running: dict[Any, tuple[EpisodeSpec, Any]] = {}

    def take() -> EpisodeSpec | None:
        # the first queued spec that needs no oracle still pending or running: an oracle, a spec
        # whose reference is known, or one whose oracle is not part of this run (run_pair drives it)
        for i, s in enumerate(queue):
            key = _ref_key(s.scenario, s.seed, s.duration_s)
            if s.perception == "oracle" or key in refs_m or key not in waiting_oracle:
                return queue.pop(i)
        return queue.pop(0) if queue and not running else None

    def submit(a: Any) -> None:
        s = take()
        if s is not None:
            running[a.run.remote(asdict(s), _ref(refs_m, s))] = (s, a)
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
                waiting_oracle.discard(_ref_key(s.scenario, s.seed, s.duration_s))
                refs_m.update(_oracle_refs(recs))
            if recs[-1]["reason"].startswith("worker crashed"):
                a = actor_cls.remote()  # the process died (e.g. a SUMO segfault): replace it
            for b in [a, *idle]:
                idle[:] = [x for x in idle if x is not b]
                submit(b)
            yield s, recs


def _ref(refs_m: dict[tuple[Any, ...], float] | None, spec: EpisodeSpec) -> float | None:
    """The known oracle progress of ``spec``'s (scenario, seed, horizon), if any."""
    return None if refs_m is None else refs_m.get(_ref_key(spec.scenario, spec.seed, spec.duration_s))


def _ref_key(scenario: str, seed: int, horizon_s: float | None) -> tuple[Any, ...]:
    return (scenario, int(seed), None if horizon_s is None else float(horizon_s))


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


# --- suite driver ------------------------------------------------------------------------------


def episode_key(rec: dict[str, Any]) -> tuple[Any, ...]:
    """(cell, scenario, seed): one episode of a run (older records without a cell use the model)."""
    return (rec.get("cell") or f"{rec.get('perception')}:{rec.get('model')}:{rec.get('corruption')}@{rec.get('severity')}", rec.get("scenario"), rec.get("seed"))


def latest_records(recs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The last record of every episode (a resumed or re-run episode counts once), in file order."""
    latest: dict[tuple[Any, ...], dict[str, Any]] = {}
    for r in recs:
        latest.pop(episode_key(r), None)
        latest[episode_key(r)] = r
    return list(latest.values())


def summarize(records: list[dict[str, Any]], by_scenario: bool = False) -> list[dict[str, Any]]:
    """One row per cell (per (cell, scenario) with ``by_scenario``), oracle first, then cells in the
    order they first appear, scenarios sorted; deterministic.

    Every row also carries its ``paired_*`` comparison (:func:`metrics.power.against_reference`)
    with its **reference cell**: the run's oracle cell (the first oracle row; of the same scenario
    with ``by_scenario``), which drives every (scenario, seed) a cell drives (common random numbers).
    """
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in latest_records(records):
        key = (r["perception"], str(r.get("model", "")), r["corruption"], r["severity"], episode_key(r)[0])
        key += (str(r["scenario"]),) if by_scenario else ()
        groups.setdefault(key, []).append(r)
    first = {k[:5]: i for i, k in reversed(list(enumerate(groups)))}
    rows = []
    order = sorted(groups, key=lambda k: (k[0] != "oracle", first[k[:5]], k[5:]))
    refs: dict[tuple[Any, ...], tuple[Any, ...]] = {}
    for k in order:
        if k[0] == "oracle":
            refs.setdefault(k[5:], k)
    for key in order:
        eps = sorted(groups[key], key=lambda r: (r["scenario"], r["seed"]))
        row = {"cell": key[4], "perception": key[0], "model": key[1], "corruption": key[2], "severity": key[3]}
        if by_scenario:
            row["scenario"] = key[5]
        row.update(aggregate(eps))
        ref = refs.get(key[5:])
        row.update(against_reference(eps, groups[ref] if ref else None, ref[4] if ref else None, is_reference=ref == key))
        rows.append(_jsonable(row))
    return rows


def write_by_scenario(records: list[dict[str, Any]], out_dir: Path) -> None:
    """by_scenario.{md,csv,tex}: the summary split per scenario (which scenario a cell fails on)."""
    write_table(dose_response_table(summarize(records, by_scenario=True)), out_dir, "by_scenario")


def ci_text(value: Any, ci: Any, decimals: int, scale: float = 1.0) -> str:
    """``12.3 [10.1, 14.2]`` (empty when the value is missing; ``[-]`` without an interval)."""
    if value is None or not math.isfinite(float(value)):
        return ""
    txt = f"{float(value) * scale:.{decimals}f}"
    if ci is None or len(ci) != 2 or any(c is None or not math.isfinite(float(c)) for c in ci):
        return txt + " [-]"
    return f"{txt} [{float(ci[0]) * scale:.{decimals}f}, {float(ci[1]) * scale:.{decimals}f}]"


def write_summary(rows: list[dict[str, Any]], out_dir: Path) -> str:
    """Write summary.{md,csv,tex,json}; returns the Markdown table."""
    cols = [paired_column(k, h) if k.startswith("paired_") else Column(k, h) for k, h in SUMMARY_COLUMNS]
    caption = (
        "Closed-loop suite summary: DS, RC and SR (%) are per-episode means over ok episodes with 95 % "
        "percentile bootstrap CIs (1000 resamples, seed 0); collisions, at-fault collisions, phantom "
        "braking and missed obstacles are dataset-level rates (summed events over summed km) with exact "
        f"Poisson 95 % CIs. IoU columns: {IOU_AGGREGATION}; 'IoU veh (dataset)': {IOU_DATASET_AGGREGATION}. "
        "Reference cell ('vs'): the run's oracle cell. " + PAIRED_NOTE.format(ds=TARGET_DS, ratio=TARGET_RATIO)
    )
    shown = []
    for r in rows:
        d = dict(r)
        for key, dec, scale in CI_TEXT:
            d[f"{key}_txt"] = ci_text(r.get(key), r.get(f"{key}_ci"), dec, scale)
        d.update(paired_text(r))
        shown.append(d)
    table = Table(cols, shown, caption=caption, label="tab:closed-loop", decimals=2)
    md = to_markdown(table)
    (out_dir / "summary.md").write_text(md + "\n")
    (out_dir / "summary.csv").write_text(to_csv(table))
    (out_dir / "summary.tex").write_text(to_latex(table) + "\n")
    (out_dir / "summary.json").write_text(json.dumps(rows, indent=1, sort_keys=True) + "\n")
    if sum(r["perception"] != "oracle" for r in rows) >= 2:  # several cells: dose-response and correlations
        from reports.figures import driving_vs_iou_cells  # noqa: PLC0415 - matplotlib only when drawing
        write_table(dose_response_table(rows), out_dir, "dose_response")
        corrs = _jsonable(cell_correlations(rows))
        (out_dir / "cell_correlations.json").write_text(json.dumps(corrs, indent=1, sort_keys=True) + "\n")
        write_table(cell_correlation_table(corrs), out_dir, "cell_correlations")
        driving_vs_iou_cells(rows, out_dir / "driving_vs_iou.png")
        driving_vs_iou_cells(rows, out_dir / "driving_vs_corridor_iou.png", x_key="iou_corridor")
        driving_vs_iou_cells(rows, out_dir / "driving_vs_drivable_iou.png", x_key="iou_drivable")
    return md


def _spec_key(spec: EpisodeSpec) -> tuple[Any, ...]:
    return (spec.label, spec.scenario, int(spec.seed))


def _oracle_refs(recs: list[dict[str, Any]]) -> dict[tuple[Any, ...], float]:
    """(scenario, seed, horizon) -> progress of its ok oracle episode (the EP reference)."""
    return {
        _ref_key(r["scenario"], r["seed"], r.get("horizon_s")): float(r["progress_m"])
        for r in recs
        if r.get("perception") == "oracle" and r.get("status") == "ok" and r.get("progress_m") is not None
    }


def failed_episodes(recs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The episodes whose latest record failed (SUMO fault, crash): the suite's exit code is 1."""
    return [r for r in latest_records(recs) if r.get("status") != "ok"]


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
        refs = {**(references_m or {}), **_oracle_refs(existing)}
        pending = [s for s in with_snapshots(specs) if _spec_key(s) not in done]
        log(f"{len(specs) - len(pending)} episodes done, {len(pending)} to run ({executor})")
        if executor == "ray":
            import ray  # noqa: PLC0415 - Ray (~0.3 s) only when it runs episodes, not for --help

            ray.init(address=address, num_cpus=None if address else workers, include_dashboard=False, logging_level="warning", ignore_reinit_error=True)
            try:
                for spec, recs in _ray_map(pending, workers, isolate, refs):
                    _store(path, out_dir, recs)
                    refs.update(_oracle_refs(recs))
                    _log_episode(log, spec, recs[-1])
            finally:
                ray.shutdown()
        else:
            for spec in pending:
                recs = run_pair(spec, _ref(refs, spec))
                _store(path, out_dir, recs)
                refs.update(_oracle_refs(recs))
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


#: Keys a sweep cell may set (scenarios/suites/sweep*.yaml, key ``cells``).
CELL_KEYS: tuple[str, ...] = (
    "name", "perception", "profile", "condition", "corruption", "severity", "vehicle_error", "map_error",
    "model", "model_args", "checkpoint", "perception_every", "profiles",
)
#: Conditions the surrogate models for a corruption name (its --corruption picks the condition).
SURROGATE_CONDITIONS: dict[str, str] = {"night": "night", "low_light": "night", "rain": "rain", "night_rain": "night", "night+rain": "night"}


def _suite_extras(suite: str) -> dict[str, Any]:
    """The sweep keys of a suite file (``cells``, ``duration_s``, ``iou_every``); {} for a plain suite."""
    path = Path(suite)
    if not path.is_file():
        path = SUITE_DIR / f"{suite}.yaml"
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise UsageError(f"cannot read suite {suite!r}: {exc}") from None
    return {k: data[k] for k in ("cells", "duration_s", "iou_every") if k in data} if isinstance(data, dict) else {}


def _int_in(value: Any, what: str, lo: int, hi: int) -> int:
    """``value`` as an int in [lo, hi], else a UsageError naming ``what`` (YAML gives any type)."""
    if isinstance(value, bool) or not isinstance(value, int | str):
        raise UsageError(f"{what} must be an integer in {lo}..{hi}, got {value!r}")
    try:
        n = int(value)
    except ValueError:
        raise UsageError(f"{what} must be an integer in {lo}..{hi}, got {value!r}") from None
    if not lo <= n <= hi:
        raise UsageError(f"{what} must be in {lo}..{hi}, got {n}")
    return n


def _cell_specs(cell: Any, where: str, names: list[str], seeds: list[int], args: argparse.Namespace, extras: dict[str, Any]) -> list[EpisodeSpec]:
    """The episodes of one sweep cell (raises UsageError naming the cell and the bad key)."""
    if not isinstance(cell, dict):
        raise UsageError(f"{where}: a cell must be a mapping with keys from {list(CELL_KEYS)}, got {cell!r}")
    unknown = sorted(set(cell) - set(CELL_KEYS))
    if unknown:
        raise UsageError(f"{where}: unknown cell key(s) {unknown}; allowed: {list(CELL_KEYS)}")
    if "name" not in cell:
        raise UsageError(f"{where}: every cell needs a 'name' (its row label and resume key)")
    perception = str(cell.get("perception", "oracle"))
    corruption = str(cell.get("corruption", "none"))
    if perception == "oracle" and (corruption != "none" or "severity" in cell):
        raise UsageError(
            f"{where}: an oracle cell reads the ground truth, so corruption / severity would do nothing; "
            "remove them or set perception: surrogate or network"
        )
    if corruption == "none" and "severity" in cell:
        raise UsageError(f"{where}: severity without a corruption would do nothing; add corruption: NAME or remove it")
    severity = _int_in(cell.get("severity", 0 if corruption == "none" else 3), f"{where}: severity", 1 if corruption != "none" else 0, 5)
    perception_every = _int_in(cell.get("perception_every", args.perception_every), f"{where}: perception_every", 1, 1000)
    condition = str(cell.get("condition", SURROGATE_CONDITIONS.get(corruption, "day") if perception == "surrogate" else "day"))
    try:
        v_err, m_err = float(cell.get("vehicle_error", 1.0)), float(cell.get("map_error", 1.0))
    except (TypeError, ValueError):
        raise UsageError(f"{where}: vehicle_error and map_error must be numbers") from None
    if perception != "surrogate" and (v_err != 1.0 or m_err != 1.0):
        raise UsageError(f"{where}: vehicle_error / map_error degrade a surrogate; set perception: surrogate")
    duration = args.duration_s if args.duration_s is not None else extras.get("duration_s")
    if duration is not None:
        try:
            duration = float(duration)
        except (TypeError, ValueError):
            duration = math.nan
        if not 0.0 < duration <= 86400.0:  # NaN fails too
            what = "--duration-s" if args.duration_s is not None else f"suite {args.suite!r}: duration_s"
            raise UsageError(f"{what} must be seconds in (0, 86400], got {args.duration_s if args.duration_s is not None else extras['duration_s']!r}")
    model_args = cell.get("model_args", args.model_args if isinstance(args.model_args, dict) else parse_model_args(args.model_arg, args.model_args))
    if not isinstance(model_args, dict) or not all(isinstance(k, str) for k in model_args):
        raise UsageError(f"{where}: model_args must be a mapping of factory argument names to values")
    iou_every = args.iou_every if args.iou_every is not None else _int_in(extras.get("iou_every", 1), f"suite {args.suite!r}: iou_every", 1, 100000)
    return [
        EpisodeSpec(
            n, int(seed), perception, corruption, severity if corruption != "none" else 0, condition,
            str(cell.get("profile", "bevcar")), str(cell.get("model", args.model)), cell.get("checkpoint", args.checkpoint),
            None if duration is None else float(duration), perception_every=perception_every,
            corruption_seed=args.corruption_seed, cell=str(cell["name"]), vehicle_error=v_err, map_error=m_err,
            profiles_file=cell.get("profiles", args.profiles),
            iou_every=iou_every, model_args=tuple(sorted(model_args.items())),
        )
        for n in names
        for seed in seeds
    ]


def _check_specs(specs: list[EpisodeSpec]) -> None:
    """Fail before any episode runs on a perception that cannot be built (unknown profile, corruption)."""
    seen: set[tuple[Any, ...]] = set()
    for s in specs:
        key = (s.perception, s.profile, s.condition, s.corruption, s.vehicle_error, s.map_error)
        if key in seen:
            continue
        seen.add(key)
        if s.perception not in ("oracle", "surrogate", "network"):
            raise UsageError(f"cell {s.label!r}: unknown perception {s.perception!r}; use oracle, surrogate or network")
        if s.perception == "surrogate":
            measured = s.profile.startswith("measured:")  # fitted at its own corruption: any name goes
            if s.corruption != "none" and s.corruption not in SURROGATE_CONDITIONS and not measured:
                raise UsageError(
                    f"the surrogate models day/rain/night only; --corruption {s.corruption!r} needs --perception network "
                    "(or a measured:* profile fitted at that corruption)"
                )
            try:
                make_perception(s)
            except (ValueError, KeyError, OSError, BoundaryError) as exc:
                raise UsageError(f"cell {s.label!r}: surrogate profile {s.profile!r} at condition {s.condition!r}: {exc}") from None
        if s.perception == "network" and s.corruption != "none":
            try:
                get_corruption(s.corruption)
            except (KeyError, ValueError) as exc:
                raise UsageError(f"unknown corruption {s.corruption!r}: {exc}") from None
    networks = {(s.config, s.checkpoint, s.model_args): s for s in specs if s.perception == "network"}
    for s in networks.values():
        try:
            check_network_model(s)
        except BoundaryError as exc:
            raise UsageError(f"cell {s.label!r}: {exc}") from None


def build_specs(args: argparse.Namespace) -> list[EpisodeSpec]:
    """The suite's episodes from the parsed command line (raises UsageError on bad input).

    A suite with ``cells`` (a sweep) runs every cell on every (scenario, seed); ``--cells`` picks
    some by name. A plain suite runs the command line's perception; its oracle reference episodes
    are listed first.
    """
    _defaults(args)
    # the command line's profile is checked even where no cell uses it: a typo must not run a suite
    resolve_profile(args.profile, args.profiles)
    try:
        scns = load_suite(args.suite)
        seeds = list(range(args.seeds)) if args.seeds is not None else suite_seeds(args.suite)
    except (ScenarioError, OSError) as exc:
        raise UsageError(f"bad suite {args.suite!r}: {exc}") from None
    if not seeds:
        raise UsageError(f"suite {args.suite!r} has no seeds (seeds: []); list at least one seed in the suite file or pass --seeds N")
    names = [s.name if s.source is None or s.source.parent.resolve() == SCENARIO_DIR.resolve() else str(s.source) for s in scns]
    extras = _suite_extras(args.suite)
    if "cells" in extras:
        cells = extras["cells"]
        if not isinstance(cells, list) or not cells:
            raise UsageError(f"suite {args.suite!r}: key 'cells' must be a non-empty list of cell mappings")
        if args.cells:
            want = [c.strip() for c in args.cells.split(",") if c.strip()]
            known = [c.get("name") for c in cells if isinstance(c, dict)]
            missing = [w for w in want if w not in known]
            if missing:
                raise UsageError(f"--cells names unknown cell(s) {missing}; the suite has {known}")
            cells = [c for c in cells if c.get("name") in want]
        specs: list[EpisodeSpec] = []
        for i, cell in enumerate(cells):
            specs += _cell_specs(cell, f"suite {args.suite!r} cells[{i}]", names, seeds, args, extras)
        labels = [c["name"] for c in cells]
        if len(set(labels)) != len(labels):
            raise UsageError(f"suite {args.suite!r}: cell names must be unique, got {labels}")
        # seed-major (stable: cell order, then scenario order, within a seed), so a sweep stopped
        # early holds about as many episodes in every cell
        pos = {seed: i for i, seed in enumerate(seeds)}
        specs.sort(key=lambda s: pos[s.seed])
    else:
        if args.cells:
            raise UsageError(f"--cells needs a sweep suite (one with 'cells'); {args.suite!r} has none")
        corruption = args.corruption or "none"
        severity = int(args.severity) if corruption != "none" else 0
        condition = SURROGATE_CONDITIONS.get(corruption, "day") if args.perception == "surrogate" else "day"
        if args.perception == "oracle" and corruption != "none":
            raise UsageError(
                f"--corruption {corruption} does nothing with --perception oracle (it reads the ground truth); "
                "use --perception surrogate or network (the oracle reference cell is added)"
            )
        cell = {"name": "", "perception": args.perception, "corruption": corruption, "condition": condition,
                "profile": args.profile, "vehicle_error": args.degrade[0], "map_error": args.degrade[1]}
        if corruption != "none":
            cell["severity"] = severity
        specs = _cell_specs(cell, "command line", names, seeds, args, extras)
        specs = [replace(s, cell="") for s in specs]
        if args.perception != "oracle":
            specs = [oracle_spec(s) for s in specs] + specs
    _check_specs(specs)
    return specs


def _degrade_arg(text: str) -> tuple[float, float]:
    """``vehicle=1.5,map=2`` -> (1.5, 2.0)."""
    out = {"vehicle": 1.0, "map": 1.0}
    for part in text.split(","):
        key, _, val = part.partition("=")
        if key.strip() not in out:
            raise argparse.ArgumentTypeError(f"unknown degradation {key.strip()!r}; write vehicle=E,map=E")
        try:
            out[key.strip()] = float(val)
        except ValueError:
            raise argparse.ArgumentTypeError(f"degradation {key.strip()} needs a number, got {val!r}") from None
    return out["vehicle"], out["map"]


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
    ap.add_argument("--report-only", action="store_true", help="rewrite the summary, tables and figure of --out from its episodes.jsonl; runs nothing (safe while the run goes on)")
    ap.add_argument("--executor", default="inproc")
    ap.add_argument("--address", default=None, help="ray: attach to a running cluster (e.g. ray://HEAD:10001 or auto)")
    ap.add_argument("--workers", type=int, default=None, help="ray: parallel episodes (default 2)")
    ap.add_argument("--isolate", action="store_true", help="ray: a fresh worker process per episode (max_calls=1)")
    ap.add_argument("--model", default=None, help="model for --perception network: a preset or installed plug-in (python -m bevcar.models list), MODULE:FACTORY or PATH.py:FACTORY[@PYTHON]")
    ap.add_argument("--model-arg", action="append", metavar="KEY=VALUE", help="factory argument of a plug-in model (repeatable)")
    ap.add_argument("--model-args", metavar="FILE.yaml", help="factory arguments of a plug-in model from a YAML mapping")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--profile", default=None, help="surrogate profile: bevcar (= paper:bevcar), paper:camera-only, measured:MODEL:RUN (python -m sim.closedloop.surrogate list)")
    ap.add_argument("--profiles", default=None, help="surrogate profile file of your own fit (measured:* profiles)")
    ap.add_argument("--degrade", type=_degrade_arg, default=(1.0, 1.0), help="surrogate dose: vehicle=E,map=E (1 = the fitted profile)")
    ap.add_argument("--cells", default=None, help="sweep suites: run only these cells (comma-separated names)")
    ap.add_argument("--duration-s", type=float, default=None, help="cap every scenario's duration (CI / smoke runs)")
    ap.add_argument("--iou-every", type=int, default=None, help="score the IoU of every k-th frame (default: the suite's iou_every, else 1)")
    ap.add_argument("--perception-every", type=int, default=1, help="perceive every k-th step and hold (5 = 2 Hz keyframes)")
    return ap


def _check_combinations(args: argparse.Namespace) -> None:
    """Refuse an option that would do nothing with the others given (never ignore it silently);
    then fill in the defaults of the options that were left out."""
    ray_only = [o for o, v in (("--workers", args.workers), ("--address", args.address), ("--isolate", args.isolate or None)) if v is not None]
    if args.executor != "ray" and ray_only:
        raise UsageError(f"{' '.join(ray_only)}: only used with --executor ray; add it, or drop {' '.join(ray_only)}")
    try:
        sweep = "cells" in _suite_extras(args.suite)
    except UsageError:
        sweep = True  # an unreadable suite: build_specs names the problem
    if not sweep:  # a sweep's cells may use any of these
        network_only = [o for o, v in (("--model", args.model), ("--model-arg", args.model_arg), ("--model-args", args.model_args),
                                       ("--checkpoint", args.checkpoint)) if v]  # fmt: skip
        if network_only and args.perception != "network":
            raise UsageError(f"{' '.join(network_only)}: only used with --perception network, not {args.perception}; drop it")
        surrogate_only = [o for o, v in (("--profile", args.profile), ("--profiles", args.profiles)) if v]
        if surrogate_only and args.perception != "surrogate":
            raise UsageError(f"{' '.join(surrogate_only)}: only used with --perception surrogate, not {args.perception}; drop it")
    _defaults(args)


def _defaults(args: argparse.Namespace) -> None:
    """The defaults of options left out (None on the command line, so a given one is seen)."""
    args.workers = 2 if args.workers is None else args.workers
    args.model = args.model or "tiny"
    args.profile = args.profile or "bevcar"


def _check(args: argparse.Namespace) -> None:
    """Option values that argparse cannot check (raises UsageError naming the option)."""
    check_out_folder(args.out)
    _check_combinations(args)
    if args.executor == "ray" and args.address is None:  # on this machine: one SUMO process per worker
        check_jobs(args.workers, "--workers")
    if args.perception not in ("oracle", "surrogate", "network"):
        raise UsageError(f"unknown perception {args.perception!r}; use oracle, surrogate or network")
    if args.executor not in ("inproc", "ray"):
        raise UsageError(f"unknown executor {args.executor!r}; use inproc or ray")
    if args.perception_every < 1:
        raise UsageError("--perception-every must be >= 1")
    if args.iou_every is not None and args.iou_every < 1:
        raise UsageError("--iou-every must be >= 1")
    if args.seeds is not None and args.seeds < 1:
        raise UsageError("--seeds must be >= 1")
    if not 1 <= args.severity <= 5:
        raise UsageError("--severity must be in 1..5")
    if args.corruption_seed < 0:
        raise UsageError("--corruption-seed must be >= 0")
    if args.workers < 1:
        raise UsageError("--workers must be >= 1")
    if args.checkpoint and not Path(args.checkpoint).is_file():
        raise UsageError(f"checkpoint not found: {args.checkpoint}")
    args.model_args = parse_model_args(args.model_arg, args.model_args)


def main(argv: list[str] | None = None) -> int:
    """Entry point: bad input is one line on stderr and exit code 2; failed episodes exit 1."""

    def body() -> int:
        try:
            args = _parser().parse_args(argv)
        except SystemExit as exc:  # --help
            return int(exc.code or 0)
        _check(args)
        out = Path(args.out)
        if args.report_only:
            if not (out / "episodes.jsonl").is_file():
                raise UsageError(f"--report-only: {out / 'episodes.jsonl'} not found; run the suite into --out first")
            recs = records.read(out / "episodes.jsonl").records
            print(write_summary(summarize(recs), out))
            write_by_scenario(recs, out)
            return 0
        specs = build_specs(args)
        run_suite(specs, out, resume=args.resume, executor=args.executor, address=args.address, workers=args.workers, isolate=args.isolate)
        failed = failed_episodes(records.read(out / "episodes.jsonl").records)
        if failed:
            names = "; ".join(f"{r.get('cell') or r.get('perception')} {r['scenario']} seed {r['seed']}: {r.get('reason', '')}" for r in failed[:20])
            more = f" (and {len(failed) - 20} more)" if len(failed) > 20 else ""
            print(f"{PROG}: {len(failed)} episode(s) failed: {names}{more}", file=sys.stderr)
            return 1
        return 0

    return run_cli(PROG, body)


if __name__ == "__main__":
    # Run the importable module's main, not this __main__ copy's: Ray pickles the episode worker
    # by its module name, and a worker process can import bevcar.suite but not this __main__.
    from bevcar.suite import main as _importable_main

    raise SystemExit(_importable_main())
