"""The episodes of a suite from its file and the command line: a sweep's cells, or the command
line's perception with its oracle reference, each checked before any episode runs.

Why checked here: an unknown profile, corruption or cell key, or a model that cannot be loaded,
is one line and exit code 2, not a failure found episode by episode.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import yaml

from bevcontract.errors import BoundaryError, UsageError
from bevcar.episodes.perception import check_network_model, make_perception
from bevcar.episodes.spec import EpisodeSpec, oracle_spec
from bevcar.models.registry import parse_model_args
from corruptions import get_corruption
from scenarios import SCENARIO_DIR, SUITE_DIR, ScenarioError, load_suite, suite_seeds
from sim.closedloop.surrogate.profiles import resolve_profile


#: Keys a sweep cell may set (scenarios/suites/sweep*.yaml, key ``cells``).
CELL_KEYS: tuple[str, ...] = (
    "name", "perception", "profile", "condition", "corruption", "severity", "vehicle_error", "map_error",
    "model", "model_args", "checkpoint", "perception_every", "profiles",
)
#: Conditions the surrogate models for a corruption name (its --corruption picks the condition).
SURROGATE_CONDITIONS: dict[str, str] = {"night": "night", "low_light": "night", "rain": "rain", "night_rain": "night", "night+rain": "night"}


def suite_extras(suite: str) -> dict[str, Any]:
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


def check_specs(specs: list[EpisodeSpec]) -> None:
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
    fill_defaults(args)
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
    extras = suite_extras(args.suite)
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
    check_specs(specs)
    return specs


def fill_defaults(args: argparse.Namespace) -> None:
    """The defaults of options left out (None on the command line, so a given one is seen)."""
    args.workers = 2 if args.workers is None else args.workers
    args.model = args.model or "tiny"
    args.profile = args.profile or "bevcar"
