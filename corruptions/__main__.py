"""Command line: ``python -m corruptions list``, ``gallery --out DIR`` and ``export`` (a corrupted
copy of a nuScenes-format dataset, :mod:`corruptions.export`).

The gallery's default input is the simulator's demo drive (``--source sim``); this entry point,
not the library, imports the simulator, because the corruptions package sits below it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from bevcontract import CAMERA_NAMES, RADAR_NAMES, SensorFrame
from bevcontract.errors import UsageError, check_out_folder, run_cli
from sim.frame_source import EVAL_SEED_OFFSET, SimStreamSpec, checked_scenario, sim_frames
from sim.sensors.demo import demo_sequence as sim_demo_sequence

from .export import export_corrupted
from .base import CorruptionError
from .gallery import (
    GALLERY_HW,
    HISTORY_FRAMES,
    default_frame_and_history,
    resolve_names,
    write_gallery,
)
from .io import load_frame
from .registry import ALIASES, all_corruptions

PROG = "python -m corruptions"


def _format_param(values: tuple) -> str:  # type: ignore[type-arg]
    return "/".join(str(v) for v in values)


def cmd_list(args: argparse.Namespace) -> int:
    """Print the registry: name, group, severities, what it simulates, description, parameters."""
    for c in all_corruptions():
        sev = f"{c.severities[0]}-{c.severities[-1]}" + ("" if c.graded else " (binary)")
        hist = " [needs history]" if c.needs_history else ""
        print(f"{c.name:24s} {c.group:15s} severities {sev}{hist}")
        print(f"    simulates: {c.simulates}")
        print(f"    algorithm: {c.description}")
        if args.verbose:
            for k, v in c.params.items():
                print(f"    {k}: {_format_param(v)}")
            print(f"    source: {c.anchor}")
    print()
    print(
        f"per-sensor variants: camera_crash:<{'|'.join(CAMERA_NAMES)}>, "
        f"radar_outage:<{'|'.join(RADAR_NAMES)}>"
    )
    print(f"composites: 'a+b' (stage order), aliases {ALIASES}")
    return 0


def _scenario_drive(scenario: str, seed: int) -> tuple[SensorFrame, tuple[SensorFrame, ...], str]:
    """(frame, history most recent first, label): the last of HISTORY_FRAMES + 1 consecutive
    simulation steps of ``scenario`` (an evaluation episode seed, so never a training scene)."""
    h, w = GALLERY_HW
    spec = SimStreamSpec(
        (scenario,), HISTORY_FRAMES + 1, EVAL_SEED_OFFSET + seed, (h, w), stride=1,
        frames_per_episode=HISTORY_FRAMES + 1,
    )  # fmt: skip
    seq = [frame for frame, _ in sim_frames(spec)]
    return seq[-1], tuple(reversed(seq[:-1])), f"{scenario} seed {EVAL_SEED_OFFSET + seed}"


def cmd_gallery(args: argparse.Namespace) -> int:
    """Write the PNG grids (every argument is checked before the folder is created)."""
    if args.frame and args.scenario:
        raise UsageError("give --frame or --scenario, not both")
    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    out = check_out_folder(args.out)
    names = [n.strip() for n in args.only.split(",") if n.strip()] or None
    if names is not None:  # aliases resolved here, so "night" picks low_light's rows
        try:
            names = [c.name for c in resolve_names(names)]
        except CorruptionError as err:  # names the unknown one and lists the valid names
            raise UsageError(f"--only: {err}") from None
    history: tuple = ()  # type: ignore[type-arg]
    if args.frame:
        frame, label = load_frame(args.frame), f"frame {args.frame}"
    elif args.scenario:
        checked_scenario(args.scenario)
        frame, history, label = _scenario_drive(args.scenario, args.seed)
    elif args.source == "demo":
        frame, history, label = default_frame_and_history()
    else:  # the simulator's hand-built demo world, oldest frame first
        h, w = GALLERY_HW
        seq = sim_demo_sequence(HISTORY_FRAMES + 1, width=w, height=h)
        frame, history, label = seq[-1], tuple(reversed(seq[:-1])), "sim.sensors.demo"
    for p in write_gallery(
        out, frame=frame, history=history, camera=args.camera, seed=args.seed, names=names,
        label=label,
    ):  # fmt: skip
        print(p)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Write a corrupted copy of a nuScenes-format dataset (corruptions.export)."""
    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    try:
        severity = int(args.severity)
    except ValueError:
        raise UsageError(f"--severity {args.severity!r}: give one level, 1-5") from None
    rec = export_corrupted(Path(args.dataroot), args.version, check_out_folder(args.out), args.corruption, severity, args.seed)
    print(
        f"wrote {args.out}: {rec['corruption']}@{rec['severity']} on {rec['samples']} samples "
        f"({rec['images']} images, {rec['radar_files']} radar files changed)"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog=PROG, description="Corruption registry tools."
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    p_list = sub.add_parser("list", help="print the corruption registry")
    p_list.add_argument(
        "-v", "--verbose", action="store_true", help="also print parameter tables and sources"
    )
    p_list.set_defaults(func=cmd_list)
    p_gal = sub.add_parser("gallery", help="write PNG grids (corruption x severity)")
    p_gal.add_argument("--out", required=True, help="output directory")
    p_gal.add_argument(
        "--frame", default=None, help="a frame .npz written by corruptions.io.save_frame"
    )
    p_gal.add_argument(
        "--scenario",
        help="frames of this SUMO scenario (name, YAML or .net.xml) instead of the demo drive",
    )
    p_gal.add_argument(
        "--source",
        default="auto",
        choices=("auto", "sim", "demo"),
        help="frames when --frame is not given: the simulator's demo drive (sim, auto) or the "
        "package's own synthetic drive (demo)",
    )
    p_gal.add_argument("--camera", default="CAM_FRONT", choices=CAMERA_NAMES)
    p_gal.add_argument("--seed", type=int, default=0)
    p_gal.add_argument(
        "--only",
        default="",
        help="comma-separated corruption names (python -m corruptions list); aliases such as "
        "night, per-sensor variants and a+b composites work as elsewhere",
    )
    p_gal.set_defaults(func=cmd_gallery)
    p_exp = sub.add_parser("export", help="write a corrupted copy of a nuScenes-format dataset")
    p_exp.add_argument("--dataroot", required=True, help="the dataset's folder (holds VERSION/, samples/, sweeps/)")
    p_exp.add_argument("--version", required=True, help="version folder, e.g. v1.0-mini")
    p_exp.add_argument("--out", required=True, help="new (or empty) folder for the corrupted copy")
    p_exp.add_argument("--corruption", required=True, help="corruption name (python -m corruptions list)")
    p_exp.add_argument("--severity", required=True, help="severity 1-5 (binary corruptions: 1)")
    p_exp.add_argument("--seed", type=int, default=0, help="corruption seed")
    p_exp.set_defaults(func=cmd_export)
    args = ap.parse_args(argv)
    return run_cli(PROG, lambda: int(args.func(args)))


if __name__ == "__main__":
    sys.exit(main())
