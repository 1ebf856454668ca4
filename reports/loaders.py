"""Read run directories: robustness runs (bevcar.robustness) and closed-loop suites (bevcar.suite).

The kind of a directory is told from its files, so ``reports build`` takes any mix of them:

* robustness: ``summary.json`` and/or ``run.json`` + ``records*.jsonl``. Results are rebuilt from
  the raw per-frame counts in the records when they exist (exact, and valid for a run whose
  summary was never written); otherwise ``summary.json``'s results are used as they are.
* suite: ``episodes.jsonl`` (one JSON object per episode).

Record files are read with :mod:`bevcontract.records`, the same reader the jobs use: a last
line without its newline was cut by a kill and is not counted; it is reported in
:attr:`Inputs.warnings` (``reports build`` prints one line per torn file), never dropped silently.

Episode fields follow ``sim.closedloop.recorder`` (``distance_km``, ``collision``, ``phantom_events``,
``missed_events``, ``min_ttc_s``, ``iou_vehicle``, ``iou_vehicle_0-20m`` as the ring IoU,
``iou_corridor``, ``iou_map``) and are read through alias lists (:data:`EPISODE_FIELDS`) after
flattening nested objects, so small naming differences in the suite's output do not break the
report.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from bevcontract import CONDITIONS, records
from metrics.intervals import flag_text, mce_interval, open_loop_intervals, severity_flags
from metrics.iou import IoUAccumulator
from metrics.robustness import mce, mean_relative_drop, mrr, relative_drop
from reports import ReportError

CLEAN = "clean"
Kind = Literal["robustness", "suite"]


# ----------------------------------------------------------------------------- detection


def detect_kind(path: Path) -> Kind:
    """The kind of a run directory, or a one-line :class:`ReportError` naming what is missing."""
    if not path.exists():
        raise ReportError(f"{path}: no such directory")
    if not path.is_dir():
        raise ReportError(f"{path}: not a directory (pass a run directory)")
    if (path / "episodes.jsonl").is_file():
        return "suite"
    has_records = any(path.glob("records*.jsonl"))
    if (path / "summary.json").is_file() or ((path / "run.json").is_file() and has_records):
        return "robustness"
    if records.folder_owner(path) == "reports":
        raise ReportError(f"{path}: a report folder, not a run; pass the run folders the report is built from")
    if (path / "run.json").is_file():
        raise ReportError(
            f"{path}: robustness run without results: records*.jsonl and summary.json are missing"
        )
    raise ReportError(
        f"{path}: not a run directory: expected summary.json or run.json + records*.jsonl "
        "(bevcar.robustness) or episodes.jsonl (bevcar.suite)"
    )


# ----------------------------------------------------------------------------- robustness


def split_run_key(key: str) -> tuple[str, int]:
    """("clean", 0) or (corruption, severity) of a summary run key like ``night@3``."""
    if key == CLEAN:
        return CLEAN, 0
    name, _, sev = key.rpartition("@")
    try:
        return name, int(sev)
    except ValueError:
        raise ReportError(
            f"unexpected run key {key!r}: expected 'clean' or 'name@severity'"
        ) from None


def run_key_order(key: str) -> tuple[int, str, int]:
    """Sort key: clean first, then by corruption name and severity."""
    name, sev = split_run_key(key)
    return (0 if name == CLEAN else 1, name, sev)


@dataclass
class RobustnessRun:
    """One robustness run: per-model, per-run-key IoU results and robustness figures."""

    path: Path
    args: dict[str, Any]
    results: dict[str, dict[str, dict[str, Any]]]
    robustness: dict[str, dict[str, Any]]
    complete: bool
    source: str  # "records" or "summary"
    warnings: list[str] = field(default_factory=list)  #: e.g. a torn last record line
    #: model -> provenance of its weights (file, sha256, preset, training or UNTRAINED), as the
    #: job recorded it in run.json / summary.json; empty for runs written before it did.
    weights: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: wrong-way figures (metrics.intervals.flag_text lines), rebuilt from the records
    sanity: list[str] = field(default_factory=list)
    #: model -> run key -> (scene, counts) per frame, from the records (empty from a summary):
    #: what the paired mCE interval of add_model_mce resamples
    frames: dict[str, dict[str, list[tuple[str, dict[str, Any]]]]] = field(default_factory=dict)

    @property
    def models(self) -> list[str]:
        return list(self.results)

    @property
    def corruptions(self) -> list[str]:
        """Corruptions evaluated by any model, sorted."""
        names = {split_run_key(k)[0] for r in self.results.values() for k in r}
        return sorted(names - {CLEAN})


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise ReportError(f"{path}: not valid JSON ({err.msg} at line {err.lineno})") from None


def torn_warning(rf: records.RecordFile, what: str) -> str:
    """The one-line warning of a record file whose last line was cut by a kill."""
    return (
        f"{rf.path}: torn last line ({rf.torn_bytes} bytes without a newline, a write cut by a "
        f"kill) is not counted; {what}"
    )


def _records(path: Path) -> tuple[list[dict[str, Any]], list[str]]:
    """Complete records of every records file, and a warning per file with a torn last line."""
    out: list[dict[str, Any]] = []
    warnings: list[str] = []
    for rf in records.read_all(sorted(path.glob("records*.jsonl"))):
        out.extend(rf.records)
        if rf.torn:
            warnings.append(
                torn_warning(rf, "rerun the job with --resume to compute that frame again")
            )
    return out, warnings


def _results_from_records(
    recs: list[dict[str, Any]], where: Path
) -> tuple[dict[str, dict[str, dict[str, Any]]], dict[str, dict[str, Any]], dict[str, dict[str, list[tuple[str, dict[str, Any]]]]]]:
    """Merge per-frame counts into per-(model, run) results like ``bevcar.openloop.summary.summarise``;
    also the mRR intervals per model and metric, and the per-frame (scene, counts) per model and run."""
    groups: dict[tuple[str, str], dict[int, dict[str, Any]]] = {}
    for r in recs:
        try:
            groups.setdefault((str(r["model"]), str(r["run"])), {})[int(r["frame_index"])] = r
        except KeyError as err:
            raise ReportError(f"{where}: a record lacks the field {err.args[0]!r}") from None
    results: dict[str, dict[str, dict[str, Any]]] = {}
    for model, run in sorted(groups, key=lambda mr: (mr[0], run_key_order(mr[1]))):
        acc = None
        frames = groups[(model, run)]
        for idx in sorted(frames):
            try:
                part = IoUAccumulator.from_result({"sums": frames[idx]["sums"]})
            except (KeyError, ValueError) as err:
                raise ReportError(
                    f"{where}: bad record ({model}, {run}, frame {idx}): {err}"
                ) from None
            acc = part if acc is None else acc.merge(part)
        assert acc is not None
        res = acc.result()
        res.pop("sums", None)
        res["n_frames"] = acc.n_frames
        results.setdefault(model, {})[run] = res
    mrr_cis: dict[str, dict[str, Any]] = {}
    all_frames: dict[str, dict[str, list[tuple[str, dict[str, Any]]]]] = {}
    for model, runs in results.items():  # the job's scene-bootstrap intervals, from the same counts
        frames = {
            run: [(str(r.get("scene", "scene")), r["sums"]["all"]) for _, r in sorted(groups[(model, run)].items())]
            for run in runs
        }  # fmt: skip
        corruption_of = {run: split_run_key(run) for run in runs if run != CLEAN}
        per_run, mrr_cis[model] = open_loop_intervals(frames, CLEAN, corruption_of)
        for run, block in per_run.items():
            runs[run]["intervals"] = block
        all_frames[model] = frames
    return results, mrr_cis, all_frames


def _sanity_from_records(recs: list[dict[str, Any]], results: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The job's sanity flags (a figure that rises with severity beyond its paired interval)."""
    lines = []
    for model, runs in results.items():
        triples: dict[str, list[tuple[str, str, Any]]] = {run: [] for run in runs}
        for r in sorted(recs, key=lambda r: int(r["frame_index"])):
            if str(r["model"]) == model and str(r["run"]) in triples:
                triples[str(r["run"])].append((str(r.get("scene", "scene")), str(r.get("frame_id", r["frame_index"])), r["sums"]["all"]))
        corruption_of = {run: split_run_key(run) for run in runs if run != CLEAN}
        lines += [flag_text(model, f) for f in severity_flags(triples, corruption_of)]
    return lines


def _robustness_block(res: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Relative drop, mean drop and mRR of vehicle IoU and map mIoU (mCE needs a baseline)."""
    if CLEAN not in res:
        return {}
    out: dict[str, Any] = {}
    for metric in ("vehicle_iou", "map_miou"):
        scores = _scores(res, metric)
        clean = res[CLEAN].get(metric)
        if not scores or not clean:
            continue
        out[metric] = {
            "clean": clean,
            "relative_drop": relative_drop(scores, clean),
            "mean_relative_drop": mean_relative_drop(scores, clean),
            "mRR": mrr(scores, clean),
        }
    return out


def _scores(res: Mapping[str, Mapping[str, Any]], metric: str) -> dict[str, dict[int, float]]:
    out: dict[str, dict[int, float]] = {}
    for key in sorted(res, key=run_key_order):
        name, sev = split_run_key(key)
        if name != CLEAN and res[key].get(metric) is not None:
            out.setdefault(name, {})[sev] = float(res[key][metric])
    return out


def add_model_mce(run: RobustnessRun, baseline: str) -> bool:
    """Fill mCE of every other model of ``run`` against its model ``baseline`` (e.g. camera-only).

    Why: bevcar.robustness computes mCE only against a separate ``--baseline`` summary; a run
    that holds both models can be compared directly. Returns False when the run lacks the model.
    """
    if baseline not in run.results:
        return False
    for model, block in run.robustness.items():
        if model == baseline:
            continue
        for metric, b in block.items():
            ms, bs = _scores(run.results[model], metric), _scores(run.results[baseline], metric)
            common = sorted(c for c in ms if c in bs and set(ms[c]) <= set(bs[c]))
            if common:
                b["mCE"] = mce(ms, bs, corruptions=common)
                b["mCE_baseline"] = baseline
                of = {f"{c}@{sev}": (c, sev) for c in common for sev in ms[c]}
                ci = mce_interval(run.frames.get(model, {}), run.frames.get(baseline, {}), of).get(metric)
                if ci is not None:
                    b["mCE_ci"] = ci
    return True


def load_robustness(path: Path) -> RobustnessRun:
    """A robustness run from its records (preferred) or its summary.json."""
    summary = _read_json(path / "summary.json") if (path / "summary.json").is_file() else None
    if isinstance(summary, list):
        raise ReportError(
            f"{path}: looks like a bevcar.suite dir (summary.json) but episodes.jsonl is missing"
        )
    if summary is not None and not isinstance(summary, dict):
        raise ReportError(f"{path / 'summary.json'}: expected a JSON object")
    run_args = (
        _read_json(path / "run.json")
        if (path / "run.json").is_file()
        else (summary or {}).get("args", {})
    )
    recs, warnings = _records(path)
    sanity: list[str] = []
    mrr_cis: dict[str, dict[str, Any]] = {}
    frames_of: dict[str, dict[str, list[tuple[str, dict[str, Any]]]]] = {}
    if recs:
        results, mrr_cis, frames_of = _results_from_records(recs, path)
        sanity = _sanity_from_records(recs, results)
        source = "records"
        frames = int(run_args.get("frames", 0) or 0)
        complete = all(r["n_frames"] >= frames for m in results.values() for r in m.values())
    else:
        if summary is None:
            raise ReportError(
                f"{path}: records*.jsonl hold no complete line and summary.json is missing"
            )
        if "results" not in summary:
            raise ReportError(f"{path / 'summary.json'}: no 'results' key")
        results = {
            m: {k: runs[k] for k in sorted(runs, key=run_key_order)}
            for m, runs in summary["results"].items()
        }
        source = "summary"
        complete = bool(summary.get("complete", True))
    robustness = {m: _robustness_block(results[m]) for m in results}
    for m, cis in mrr_cis.items():
        for metric, ci in cis.items():
            if metric in robustness.get(m, {}):
                robustness[m][metric]["mRR_ci"] = ci
    # mCE needs the baseline the CLI was given; keep it (and its interval) from the summary, as
    # the mRR interval of a run read from its summary alone.
    for m, block in (summary or {}).get("robustness", {}).items():
        for metric, b in block.items():
            mine = robustness.get(m, {}).get(metric)
            if mine is None:
                continue
            keys = ("mCE", "mCE_ci") + (() if recs else ("mRR_ci",))
            mine.update({k: b[k] for k in keys if k in b})
    if not results:
        raise ReportError(f"{path}: the run holds no results")
    weights = run_args.get("provenance") or (summary or {}).get("weights") or {}
    if not isinstance(weights, dict):
        raise ReportError(f"{path}: the run's weights provenance is not a JSON object")
    return RobustnessRun(
        path, dict(run_args), results, robustness, complete, source, warnings, dict(weights), sanity, frames_of
    )


def weights_caption(prov: Mapping[str, Any]) -> str:
    """One caption phrase for a model's weights: ``tiny = tiny.pt (sha256 1a2b3c4d5e6f, note)``
    or ``tiny = UNTRAINED random weights (seed 0)`` (the job's own captions read the same)."""
    if prov.get("kind") not in (None, "preset"):  # a plug-in: its spec, version and weights (if it says)
        own = prov.get("model") if isinstance(prov.get("model"), Mapping) else {}
        sha = str(own.get("sha256") or prov.get("source_sha256") or "")[:12]
        version = f" {prov['version']}" if prov.get("version") else ""
        return f"{prov.get('name')} = {prov.get('kind')} {prov.get('spec')}{version}" + (f" (sha256 {sha})" if sha else "")
    if not prov.get("trained"):
        return f"{prov.get('preset')} = {prov.get('training') or 'UNTRAINED random weights'}"
    training = prov.get("training") or {}
    note = training.get("note", training.get("source", "")) if isinstance(training, Mapping) else ""
    sha = str(prov.get("sha256") or "")[:12]
    return f"{prov.get('preset')} = {prov.get('weights')} (sha256 {sha}{', ' + note if note else ''})"


def run_weights_text(run: RobustnessRun) -> str:
    """Which weights made a run's numbers, for table captions and the report's notes."""
    if not run.weights:
        return f"{run.path.name}: weights not recorded (a run written before weights provenance)"
    return f"{run.path.name}: " + "; ".join(weights_caption(p) for p in run.weights.values())


# ----------------------------------------------------------------------------- suites

#: Canonical episode field -> accepted keys (after flattening nested objects with "_").
EPISODE_FIELDS: dict[str, tuple[str, ...]] = {
    "scenario": ("scenario", "scenario_name"),
    "seed": ("seed", "episode_seed"),
    "perception": ("perception", "perception_mode", "mode"),
    "model": ("model", "model_name"),
    "corruption": ("corruption", "corruption_name"),
    "severity": ("severity", "corruption_severity"),
    "status": ("status",),
    "reason": ("reason", "failure_reason", "error"),
    "driving_score": ("driving_score", "metrics_driving_score", "score"),
    "route_completion": ("route_completion", "metrics_route_completion", "route_completion_pct"),
    "collisions": (
        "collisions",
        "collision",
        "n_collisions",
        "metrics_collisions",
        "collision_count",
    ),
    "km": ("km_driven", "km", "distance_km", "metrics_km_driven"),
    "phantom_braking": (
        "phantom_events",
        "phantom_braking",
        "phantom_braking_events",
        "n_phantom_braking",
    ),
    "missed_obstacles": (
        "missed_events",
        "missed_obstacles",
        "missed_obstacle_events",
        "n_missed_obstacles",
    ),
    "min_ttc_s": ("min_ttc_s", "minimum_ttc_s", "min_ttc", "ttc_min_s"),
    "success": ("success", "succeeded", "metrics_success"),
    "iou_global": ("iou_vehicle", "iou_global", "mean_iou_global", "global_iou"),
    "iou_ring": ("iou_vehicle_0-20m", "iou_ring", "mean_iou_ring", "ring_iou"),
    "iou_corridor": ("iou_corridor", "mean_iou_corridor", "corridor_iou"),
    "iou_map": ("iou_map", "mean_iou_map", "map_iou"),
}
REQUIRED_EPISODE_FIELDS = ("perception", "status")


def _flatten(obj: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in obj.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flatten(v, f"{key}_"))
            out.setdefault(key, v)
        else:
            out[key] = v
    return out


def _pick(flat: Mapping[str, Any], aliases: Sequence[str]) -> Any:
    for a in aliases:
        if a in flat:
            return flat[a]
    # nested spellings such as {"metrics": {"collisions": 1}} or {"iou": {"global": 40}}
    for a in aliases:
        for k, v in flat.items():
            if k.endswith(f"_{a}") and not isinstance(v, Mapping):
                return v
    return None


def _num(v: Any) -> float | None:
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)) and math.isfinite(float(v)):
        return float(v)
    if isinstance(v, list):  # a list of events counts its entries
        return float(len(v))
    return None


@dataclass
class Episode:
    """One closed-loop episode in canonical field names (numbers as floats, None when absent)."""

    scenario: str
    seed: int
    perception: str
    model: str
    corruption: str
    severity: int
    ok: bool
    reason: str
    values: dict[str, float | None] = field(default_factory=dict)

    @property
    def condition(self) -> str:
        """``clean`` or ``name@severity``, as in robustness runs."""
        return (
            CLEAN
            if self.corruption in ("", CLEAN, "none")
            else f"{self.corruption}@{self.severity}"
        )

    @property
    def group(self) -> str:
        """The row label: ``oracle (gt)``, ``surrogate:camera-only``, ``network (tiny:...)``.

        A surrogate model name ends in its condition (``surrogate:<profile>:<condition>``); that
        part is dropped so one profile is one row group across corruptions.
        """
        model = self.model
        if not model or model == self.perception:
            return self.perception
        if model.startswith(f"{self.perception}:"):
            parts = model.split(":")
            if self.perception == "surrogate" and len(parts) > 2:
                # the profile name may hold colons (paper:bevcar, measured:tiny:night@3): cut at
                # the condition, the first part after the profile that names one
                cut = next((i for i in range(2, len(parts)) if parts[i] in CONDITIONS), len(parts))
                return ":".join(parts[:cut])
            return model
        return f"{self.perception} ({model})"

    @property
    def key(self) -> tuple[str, int, str, str, str, int]:
        """What identifies an episode across suite dirs (non-oracle suites rerun the oracle)."""
        return (
            self.scenario,
            self.seed,
            self.perception,
            self.model,
            self.corruption,
            self.severity,
        )


@dataclass
class Suite:
    """The episodes of one closed-loop suite directory."""

    path: Path
    episodes: list[Episode]
    meta: dict[str, Any]
    warnings: list[str] = field(default_factory=list)  #: e.g. a torn last episode line


def _episode(raw: Mapping[str, Any], where: str) -> Episode:
    flat = _flatten(raw)
    got = {name: _pick(flat, aliases) for name, aliases in EPISODE_FIELDS.items()}
    missing = [n for n in REQUIRED_EPISODE_FIELDS if got[n] is None]
    if missing:
        raise ReportError(f"{where}: episode lacks {', '.join(missing)}")
    status = str(got["status"]).lower()
    ok = status in ("ok", "success", "done", "completed")
    sev = _num(got["severity"])
    values = {
        n: _num(got[n])
        for n in (
            "driving_score",
            "route_completion",
            "collisions",
            "km",
            "phantom_braking",
            "missed_obstacles",
            "min_ttc_s",
            "success",
            "iou_global",
            "iou_ring",
            "iou_corridor",
            "iou_map",
        )
    }
    corruption = got["corruption"]
    return Episode(
        scenario=str(got["scenario"] or ""),
        seed=int(_num(got["seed"]) or 0),
        perception=str(got["perception"]),
        model=str(got["model"] or ""),
        corruption=CLEAN if corruption in (None, "", "none") else str(corruption),
        severity=int(sev or 0),
        ok=ok,
        reason=str(got["reason"] or ""),
        values=values,
    )


def load_suite(path: Path) -> Suite:
    """Episodes of a suite dir; a torn last line (a killed suite) is not counted, with a warning."""
    rf = records.read(path / "episodes.jsonl")  # a damaged (not torn) line: FileFormatError
    episodes = [
        _episode(raw, f"{path / 'episodes.jsonl'} episode {i}")
        for i, raw in enumerate(rf.records, 1)
    ]
    warnings = [torn_warning(rf, "rerun the suite with --resume to redo that episode")] if rf.torn else []
    if not episodes:
        raise ReportError(f"{path / 'episodes.jsonl'}: holds no episode")
    episodes.sort(key=lambda e: (e.group, run_key_order(e.condition), e.scenario, e.seed))
    meta: dict[str, Any] = {}
    for name in ("suite.json", "run.json", "summary.json"):
        if (path / name).is_file():
            data = _read_json(path / name)
            if isinstance(data, dict):
                meta[name] = data
    return Suite(path, episodes, meta, warnings)


# ----------------------------------------------------------------------------- all inputs


@dataclass
class Inputs:
    """Every run directory given to ``reports build``, sorted by kind."""

    robustness: list[RobustnessRun] = field(default_factory=list)
    suites: list[Suite] = field(default_factory=list)

    @property
    def warnings(self) -> list[str]:
        """One line per problem worth telling the user that does not stop the report."""
        return [w for r in self.robustness for w in r.warnings] + [
            w for s in self.suites for w in s.warnings
        ]


def load_inputs(paths: Sequence[Path]) -> Inputs:
    """Load each directory by its detected kind; the first bad one raises a one-line error."""
    if not paths:
        raise ReportError("no run directory given")
    inputs = Inputs()
    seen: set[tuple[str, int, str, str, str, int]] = set()
    for p in paths:
        kind = detect_kind(p)
        if kind == "suite":
            suite = load_suite(p)
            fresh = [e for e in suite.episodes if e.key not in seen]
            seen.update(e.key for e in fresh)
            suite.episodes = fresh  # an oracle episode shared by several suites counts once
            inputs.suites.append(suite)
        else:
            inputs.robustness.append(load_robustness(p))
    return inputs
