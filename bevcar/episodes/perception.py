"""The perception and the corruption of a closed-loop episode: a surrogate (optionally degraded
along the sweep's dose axes), the oracle, or a network model loaded once per process.

Why in bevcar and not in sim: a network cell loads any model spec through
:func:`bevcar.models.registry.load` (a preset needs torch), which sim must never import.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any

from bevcontract.errors import UsageError
from bevcar.episodes.spec import EpisodeSpec, degrade_tag
from bevcar.eval_frames import DEFAULT_RENDER_HW, EvalFrames, eval_frames
from bevcar.models import registry
from bevcar.models.registry import CheckedModel
from corruptions import get_corruption
from corruptions.stream import CorruptionStream
from sim.closedloop.perception import ModelProvider, PerceptionProvider, make_provider
from sim.closedloop.surrogate import SurrogatePEM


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
