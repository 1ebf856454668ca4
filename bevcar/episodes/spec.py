"""What one closed-loop episode is (:class:`EpisodeSpec`) and the keys that match episodes,
their records and their oracle references.

Why a module of its own: the cells that list the episodes, the executors that run them, the
resume check and the summary all key on the same (cell, scenario, seed) and (scenario, seed,
horizon) tuples; they must agree exactly.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np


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


def jsonable(v: Any) -> Any:
    """``v`` with numpy scalars as Python numbers and NaN / inf as None: records and summaries are JSON."""
    if isinstance(v, float | np.floating):
        f = float(v)
        return f if math.isfinite(f) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, tuple | list):
        return [jsonable(x) for x in v]
    if isinstance(v, dict):
        return {k: jsonable(x) for k, x in v.items()}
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


def spec_identity(spec: EpisodeSpec) -> dict[str, Any]:
    """Everything an episode was run with, as stored in its record (compared on --resume); taking
    snapshots changes nothing about the episode, so it is left out."""
    ident = jsonable(asdict(spec))
    ident.pop("snapshots", None)
    return ident  # type: ignore[no-any-return]


def oracle_spec(spec: EpisodeSpec) -> EpisodeSpec:
    """The oracle reference episode of ``spec`` (same scenario, seed and horizon)."""
    return EpisodeSpec(spec.scenario, spec.seed, "oracle", duration_s=spec.duration_s, iou_every=spec.iou_every)


def spec_key(spec: EpisodeSpec) -> tuple[Any, ...]:
    """(cell, scenario, seed) of a spec: the :func:`episode_key` its record will have."""
    return (spec.label, spec.scenario, int(spec.seed))


def ref_key(scenario: str, seed: int, horizon_s: float | None) -> tuple[Any, ...]:
    """(scenario, seed, horizon): the oracle episode every cell of that drive is compared with."""
    return (scenario, int(seed), None if horizon_s is None else float(horizon_s))


def known_progress(refs_m: dict[tuple[Any, ...], float] | None, spec: EpisodeSpec) -> float | None:
    """The known oracle progress of ``spec``'s (scenario, seed, horizon), if any."""
    return None if refs_m is None else refs_m.get(ref_key(spec.scenario, spec.seed, spec.duration_s))


def oracle_refs(recs: list[dict[str, Any]]) -> dict[tuple[Any, ...], float]:
    """(scenario, seed, horizon) -> progress of its ok oracle episode (the EP reference)."""
    return {
        ref_key(r["scenario"], r["seed"], r.get("horizon_s")): float(r["progress_m"])
        for r in recs
        if r.get("perception") == "oracle" and r.get("status") == "ok" and r.get("progress_m") is not None
    }


def episode_key(rec: dict[str, Any]) -> tuple[Any, ...]:
    """(cell, scenario, seed): one episode of a run (older records without a cell use the model)."""
    return (rec.get("cell") or f"{rec.get('perception')}:{rec.get('model')}:{rec.get('corruption')}@{rec.get('severity')}", rec.get("scenario"), rec.get("seed"))
