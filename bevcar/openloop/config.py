"""What one open-loop run is: its evaluation conditions and its validated arguments.

Why a module of its own: the parsed command line (:class:`EvalArgs`) is the one object every step
of a run reads (the folder checks, the evaluation loop, the summary), so it sits below them all.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bevcar.eval_frames import EvalFrames
from bevcar.models import registry
from bevcar.models.registry import CheckedModel

PROG = "python -m bevcar.robustness"
#: ``run.json["job"]``: how a resumed run recognises a folder this job wrote.
JOB = "bevcar.robustness"
#: Version of the run folder layout; a run of another version is not resumed into.
RUN_FORMAT = 2
CLEAN = "clean"


@dataclass(frozen=True)
class RunKey:
    """One evaluation condition: clean, or a corruption at a severity (and its benchmark name)."""

    corruption: str
    severity: int
    label: str | None = None  #: e.g. "Brightness easy" for ``--preset robobev``

    @property
    def key(self) -> str:
        return CLEAN if self.corruption == CLEAN else f"{self.corruption}@{self.severity}"


@dataclass
class EvalArgs:
    """The parsed and validated command line (``prepare`` adds the models and the baseline)."""

    corruptions: list[str]
    severities: list[int]
    data: str
    dataroot: str | None
    version: str
    split: str
    models: list[str]  #: specs as given (presets, plug-in names, MODULE:FACTORY, PATH.py:FACTORY[@PYTHON])
    checkpoint: str | None
    frames: int
    seed: int
    out: Path
    resume: bool
    device: str
    shard: tuple[int, int] | None
    scenarios: list[str]
    baseline: Path | None
    conditions: list[str] = field(default_factory=lambda: ["day"])
    preset: str | None = None
    jobs: int = 1
    model_args: dict[str, Any] = field(default_factory=dict)
    runs: list[RunKey] = field(default_factory=list)
    #: model name (records, tables) -> the loaded model, in --model order (set by prepare)
    loaded: dict[str, CheckedModel] = field(default_factory=dict)
    provenance: dict[str, dict[str, Any]] = field(default_factory=dict)
    baseline_results: dict[str, Any] | None = None

    def identity(self) -> dict[str, Any]:
        """What must match between a run and its --resume (written to ``run.json``)."""
        return {
            "job": JOB, "format": RUN_FORMAT,
            "corruptions": self.corruptions, "severities": self.severities, "preset": self.preset,
            "runs": [r.key for r in self.runs], "data": self.data,
            "dataroot": self.dataroot, "version": self.version, "split": self.split,
            "models": self.models, "model_args": self.model_args, "checkpoint": self.checkpoint,
            "frames": self.frames, "seed": self.seed, "scenarios": self.scenarios, "conditions": self.conditions,
            "weights": {m: registry.identity(p) for m, p in self.provenance.items()},
        }  # fmt: skip

    @property
    def names(self) -> list[str]:
        """The models' names (record and table keys), in --model order; known after prepare."""
        return list(self.loaded)

    @property
    def source(self) -> EvalFrames:
        """The frames this run evaluates (the report rebuilds them from ``run.json`` the same way)."""
        return EvalFrames.from_run_args(self.identity())


def run_provenance(args: EvalArgs) -> dict[str, Any]:
    """A copy of every loaded model's provenance (``run.json`` and ``summary.json["weights"]``)."""
    return {m: dict(p) for m, p in args.provenance.items()}
