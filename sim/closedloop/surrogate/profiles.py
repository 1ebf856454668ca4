"""Surrogate profiles: the paper's fit targets, the shipped and user profile files, one resolver.

Why: every user of the surrogate (the closed-loop provider, the suite, this package's CLI) must
turn a profile name into the same parameters, and refuse an unknown name the same way.

Names: ``paper:bevcar`` and ``paper:camera-only`` are fitted to the BEVCar paper's nuScenes
tables; ``measured:<model>:<run>`` (e.g. ``measured:tiny:night@3``) to a robustness run's records
of a real network. ``bevcar`` and ``camera-only`` are accepted for ``paper:bevcar`` and
``paper:camera-only``. The shipped profiles live in ``sim/closedloop/surrogate_params.json``; a
user's fit writes its own file (by default ``<run>/surrogate_profiles.json``), passed as
``profiles_file``.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

from bevcontract import CONDITIONS
from bevcontract.errors import ConfigError, FileFormatError
from sim.closedloop.surrogate.model import fixed, fixed_params

#: Format tag of a profile file (shipped and user files share it).
PROFILES_FORMAT = "sim.closedloop.surrogate/profiles-1"
SHIPPED_FILE = "surrogate_params.json"
#: Short names kept for the profiles that existed before profiles had a kind prefix.
ALIASES: dict[str, str] = {"bevcar": "paper:bevcar", "camera-only": "paper:camera-only"}

#: Fit targets (IoU %, BEVCar paper on nuScenes val; /docs/perception.md): vehicle IoU per ring
#: and over 0-50 m, (vehicle, map) per condition, and drivable area / lane from the baseline table.
PAPER_TARGETS: dict[str, dict[str, Any]] = {
    "paper:bevcar": {
        "rings": {"0-20m": 74.0, "20-35m": 56.5, "35-50m": 41.0},
        "overall_vehicle": 58.4,
        "cond": {"day": (58.3, 57.3), "rain": (59.1, 48.8), "night": (57.4, 42.4)},
        "classes": {"drivable_area": 83.3, "lane_divider": 45.3},
    },
    "paper:camera-only": {
        "rings": {"0-20m": 68.7, "20-35m": 45.8, "35-50m": 29.1},
        "overall_vehicle": 48.8,
        "cond": {"day": (48.7, 53.3), "rain": (49.9, 45.1), "night": (42.1, 39.2)},
        "classes": {"drivable_area": 81.1, "lane_divider": 40.6},
    },
}
PAPER_PROFILES: tuple[str, ...] = tuple(PAPER_TARGETS)


def shipped_path() -> Path:
    """Where the shipped profile file lives (package data next to this package)."""
    return Path(str(resources.files("sim.closedloop").joinpath(SHIPPED_FILE)))


def read_profiles_file(path: Path) -> dict[str, Any]:
    """A profile file's content; a missing or malformed file is a FileFormatError naming the fix."""
    if not path.is_file():
        raise FileFormatError(
            f"surrogate profile file {path} not found; write one with "
            "'python -m sim.closedloop.surrogate fit --from RUN_DIR'"
        )
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise FileFormatError(f"surrogate profile file {path} is not JSON ({exc}); refit it") from None
    if not isinstance(data, dict) or data.get("format") != PROFILES_FORMAT or not isinstance(data.get("profiles"), dict):
        raise FileFormatError(
            f"{path} is not a surrogate profile file (expected format {PROFILES_FORMAT!r}); "
            "write one with 'python -m sim.closedloop.surrogate fit'"
        )
    return data


@lru_cache(maxsize=1)
def _shipped() -> dict[str, Any]:
    return read_profiles_file(shipped_path())["profiles"]


def all_profiles(profiles_file: str | Path | None = None) -> dict[str, dict[str, Any]]:
    """Every known profile by name: the shipped ones, then those of ``profiles_file`` (they win)."""
    out = dict(_shipped())
    if profiles_file is not None:
        out.update(read_profiles_file(Path(profiles_file))["profiles"])
    return out


def known_profiles(profiles_file: str | Path | None = None) -> list[str]:
    """Sorted profile names (shipped plus ``profiles_file``)."""
    return sorted(all_profiles(profiles_file))


def resolve_profile(name: str, profiles_file: str | Path | None = None) -> str:
    """The canonical name of profile ``name`` (aliases resolved); ConfigError listing the known ones."""
    canon = ALIASES.get(name, name)
    known = all_profiles(profiles_file)
    if canon not in known:
        hint = "" if profiles_file else "; a measured profile of your own needs its file (--profiles FILE)"
        raise ConfigError(
            f"unknown surrogate profile {name!r}; known: {', '.join(sorted(known))}{hint}"
        )
    return canon


def params_of(profile: dict[str, Any], condition: str = "day") -> dict[str, Any]:
    """Full model parameters of one profile entry under ``condition``.

    A paper profile has one entry per condition (day / rain / night). A measured profile has
    none: its errors are those measured under its run's corruption, whatever the condition.
    """
    if condition not in CONDITIONS:
        raise ConfigError(f"unknown condition {condition!r}; use one of {CONDITIONS}")
    out = {**fixed_params(), **profile["params"]}
    conds = profile.get("conditions") or {}
    if conds:
        if condition not in conds:
            raise ConfigError(f"profile has no condition {condition!r}; use one of {sorted(conds)}")
        out.update(conds[condition])
    return out


def load_params(profile: str = "paper:bevcar", condition: str = "day", profiles_file: str | Path | None = None) -> dict[str, Any]:
    """Parameters of profile ``profile`` (name or alias) under ``condition``: what the closed loop uses."""
    name = resolve_profile(profile, profiles_file)
    return params_of(all_profiles(profiles_file)[name], condition)


def paper_reach_m(scale_m: float, own_m: dict[str, float] | None = None) -> dict[str, float]:
    """Per-class reach of a paper profile: classes with a paper IoU of their own (``own_m``) get
    their fitted reach, the others one fitted scale times their fixed class weight."""
    out = {c: round(float(scale_m) * float(w), 4) for c, w in fixed("class_weight").items()}
    out.update({c: round(float(v), 4) for c, v in (own_m or {}).items()})
    return out
