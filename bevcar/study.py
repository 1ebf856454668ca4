"""One study of one model: ``python -m bevcar.study --model M``.

Why: the testbed's answer for a model takes four CLIs whose options must agree. This job runs each
as a subprocess of its real CLI, as a user would (libsumo allows one simulation per process; each
CLI keeps its checks, records and resume rules): ``OUT/open_loop`` (``bevcar.robustness``),
``OUT/profiles`` (``sim.closedloop.surrogate fit --from``: a ``measured:NAME:RUN`` profile per run,
validated on a held-out scenario), ``OUT/closed_loop`` (``suite.yaml``: oracle, clean and a cell
per corruption x severity, run by ``bevcar.suite``), ``OUT/report`` (``reports build`` and
``study.{md,html}``: open-loop IoU, dose-response, cell correlations, surrogate validation).

Each stage logs to ``OUT/<stage>/log.txt`` and writes ``OUT/<stage>/stage.json`` (command, times,
exit code) when it ends; ``OUT/study.json`` holds the resolved configuration (written first), the
stages and the key outputs. ``--resume`` skips stages that finished with the same command and reruns
the others (with their own ``--resume`` where the CLI has one); another configuration is refused
naming the option. Exit: 0 done, 1 a stage failed (one line: stage, exit code, log), 2 bad input.
"""

from __future__ import annotations

import argparse
import codecs
import importlib.util
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from bevcontract.errors import FileFormatError, UsageError, UsageParser, check_jobs, check_out_folder, run_cli
from bevcar.models import registry
from bevcar.models.spec import is_factory_spec
from bevcar.network.config import PRESETS
from bevcar.study_page import PROFILES_FILE, write_study_page
from corruptions import CorruptionError, get_corruption
from scenarios import ScenarioError, load_scenario
from sim.closedloop.surrogate.fit import FIT_SCENARIOS, MIN_FIT_FRAMES, VALIDATION_SCENARIOS

PROG = "python -m bevcar.study"
JOB = "bevcar.study"
FORMAT = 1
STAGES = ("open_loop", "profiles", "closed_loop", "report")
#: Defaults, sized so that ``--model tiny`` finishes in well under 20 min on 2 CPU cores.
DEFAULTS = {"corruption": "night,radar_dropout", "severity": "1,3,5", "frames": 16, "seeds": 4,
            "scenarios": "highway,stopped_vehicle", "open_loop_scenarios": ",".join(FIT_SCENARIOS)}  # fmt: skip
FIT_FRAMES_PER_EPISODE = 8
#: Key outputs (study.json "outputs"), relative to --out.
OUTPUTS = {"open_loop": "open_loop/summary.md", "profiles": f"profiles/{PROFILES_FILE}", "closed_loop": "closed_loop/summary.md",
           "dose_response": "report/tables/dose_response.md", "cell_correlations": "report/tables/cell_correlations.md",
           "surrogate_validation": "report/tables/surrogate_validation.md", "report": "report/index.html", "study_page": "report/study.html"}  # fmt: skip
#: The closed loop scores the IoU of every 5th step, as scenarios/suites/sweep_measured.yaml.
IOU_EVERY = 5
#: Cost model of the estimate (s), measured with tiny on the project's shared 2-core dev box: robustness
#: 8 frames x 7 runs (night,radar_dropout @1,3,5) 110 s, 16 x 7 106 s (load varies) -> a tiny forward
#: 1.3-3 s, a radar-only run 1/6 of it (image encoding reused), start-up ~10 s; fit 7 profiles on 24 + 8
#: frames 241 s, 2 on 8 + 8 35 s -> ~1 s per profile and frame; 64 episodes 150 s; report 7 s. Full-size
#: presets: tiny x image area (16x, not measured); plug-ins: a guess (the numpy example: 0.05 s).
COST = {"tiny": 2.0, "preset": 32.0, "plugin": 0.5, "reuse": 1 / 6, "frame": 0.5, "startup": 10.0,
        "fit_frame": 1.0, "episode_fixed": 0.5, "steps_per_s": 200.0, "suite_startup": 8.0, "report": 15.0}  # fmt: skip


def _names(text: str, option: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names or len(set(names)) != len(names):
        raise UsageError(f"{option} {text!r}: give NAME[,NAME...], each name once")
    return names


def parse_severities(text: str) -> list[int]:
    """``3``, ``1,3,5`` or ``2-4`` -> sorted severities in 1..5."""
    out: set[int] = set()
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        try:
            out.update(range(int(lo), (int(hi) if sep else int(lo)) + 1))
        except ValueError:
            raise UsageError(f"--severity {text!r}: use 1-5, a list like 1,3,5 or a range like 2-4") from None
    if not out or min(out) < 1 or max(out) > 5:
        raise UsageError(f"--severity {text!r}: severities run from 1 to 5")
    return sorted(out)


def _check_model(spec: str) -> None:
    """Refuse a model spec that cannot work, without importing it (the first stage loads it)."""
    if "," in spec:
        raise UsageError(f"--model {spec!r}: a study takes one model; run one study per model")
    registry.check_spec(spec)
    target, at, python = spec.rpartition("@")
    if at and is_factory_spec(target) and not (Path(python).expanduser().is_file() or shutil.which(python)):
        raise UsageError(f"--model {spec!r}: the worker interpreter {python!r} does not exist")
    module = (target if at and is_factory_spec(target) else spec).rpartition(":")[0]
    if module.endswith(".py") and not Path(module).expanduser().is_file():
        raise UsageError(f"--model {spec!r}: file {module!r} does not exist; pass PATH.py:FACTORY with an existing file")
    if module and not module.endswith(".py") and importlib.util.find_spec(module.split(".")[0]) is None:
        raise UsageError(f"--model {spec!r}: no module {module.split('.')[0]!r} is importable here")


def _check_scenarios(text: str, option: str) -> list[str]:
    names = _names(text, option)
    for n in names:
        try:
            load_scenario(n)
        except (ScenarioError, OSError) as err:
            raise UsageError(f"{option}: {err}") from None
    return [str(Path(n).resolve()) if n.endswith((".yaml", ".yml")) else n for n in names]


def build_parser() -> argparse.ArgumentParser:
    p = UsageParser(prog=PROG, description="Open loop, fitted profiles, closed loop and report of one model.")
    add = p.add_argument
    add("--model", required=True, help="a preset or installed plug-in, MODULE:FACTORY or PATH.py:FACTORY[@PYTHON]")
    add("--model-arg", action="append", default=[], metavar="KEY=VALUE", help="factory argument of a plug-in (repeatable)")
    add("--model-args", metavar="FILE.yaml", help="factory arguments from a YAML mapping")
    add("--corruption", default=DEFAULTS["corruption"], help=f"NAME[,NAME...] (default {DEFAULTS['corruption']})")
    add("--severity", default=DEFAULTS["severity"], help=f"1-5, a list or a range (default {DEFAULTS['severity']})")
    add("--frames", type=int, default=DEFAULTS["frames"], help=f"open-loop frames (>= {MIN_FIT_FRAMES}, the fit's minimum)")
    add("--open-loop-scenarios", default=DEFAULTS["open_loop_scenarios"], help="scenarios of the open-loop and the fit frames")
    add("--fit-episodes", type=int, default=1, help=f"fit frames: episodes per open-loop scenario, {FIT_FRAMES_PER_EPISODE} frames each")
    add("--seeds", type=int, default=DEFAULTS["seeds"], help="closed-loop seeds per scenario")
    add("--scenarios", default=DEFAULTS["scenarios"], help=f"closed-loop scenarios (default {DEFAULTS['scenarios']})")
    add("--duration-s", type=float, help="cap every closed-loop episode (default: the scenario's duration)")
    add("--jobs", type=int, default=1, help="processes per stage (robustness and fit --jobs, the suite on Ray with N workers)")
    add("--out", default="runs/study", help="study folder (default runs/study)")
    add("--resume", action="store_true", help="continue the study in --out: finished stages are skipped")
    return p


def parse_args(argv: Sequence[str] | None) -> tuple[argparse.Namespace, dict[str, Any]]:
    """The command line and the resolved configuration; bad input raises a UsageError naming the option."""
    ns = build_parser().parse_args(argv)
    _check_model(ns.model)
    model_args = registry.parse_model_args(ns.model_arg, ns.model_args)
    if model_args and ns.model in PRESETS:
        raise UsageError(f"--model {ns.model!r} is a BEVCar preset; it takes no factory arguments {sorted(model_args)}")
    corruptions, canonical = _names(ns.corruption, "--corruption"), set()
    for c in corruptions:
        try:
            canonical.add(get_corruption(c).name)
        except CorruptionError as err:
            raise UsageError(f"--corruption: {err}") from None
    if len(canonical) != len(corruptions):
        raise UsageError(f"--corruption {ns.corruption!r} names one corruption twice (under an alias); give it once")
    if ns.frames < MIN_FIT_FRAMES:
        raise UsageError(f"--frames {ns.frames}: the profile fit needs at least {MIN_FIT_FRAMES} open-loop frames per run")
    for opt in ("seeds", "jobs", "fit_episodes"):
        if getattr(ns, opt) < 1:
            raise UsageError(f"--{opt.replace('_', '-')} must be >= 1")
    check_jobs(ns.jobs)
    if ns.duration_s is not None and not 0 < ns.duration_s <= 86400:
        raise UsageError(f"--duration-s {ns.duration_s}: give a positive number of seconds (at most 86400)")
    config = {
        "model": ns.model, "model_args": model_args, "corruptions": corruptions, "severities": parse_severities(ns.severity),
        "frames": ns.frames, "open_loop_scenarios": _check_scenarios(ns.open_loop_scenarios, "--open-loop-scenarios"),
        "fit_episodes": ns.fit_episodes, "seeds": ns.seeds, "scenarios": _check_scenarios(ns.scenarios, "--scenarios"),
        "duration_s": ns.duration_s,
    }  # fmt: skip
    check_out_folder(ns.out)
    return ns, json.loads(json.dumps(config, default=str))  # as study.json holds it (compared on --resume)


def check_study_folder(out: Path, config: dict[str, Any], resume: bool) -> None:
    """Refuse to mix this study into another one, or into a folder that holds something else."""
    if not out.is_dir() or not any(out.iterdir()):
        return
    if not (study := out / "study.json").is_file():
        raise UsageError(f"--out {str(out)!r} is not empty and holds no study; choose a new or empty --out")
    try:
        old = json.loads(study.read_text())
    except (OSError, ValueError):
        raise FileFormatError(f"{study} is not valid JSON; restore it or choose another --out") from None
    if not isinstance(old, dict) or old.get("job") != JOB or old.get("format") != FORMAT:
        raise UsageError(f"--out {str(out)!r}: its study.json was not written by this version of {PROG}; choose another --out")
    if not resume:
        raise UsageError(f"--out {str(out)!r} already holds a study; pass --resume to continue it or choose another --out")
    opt = {"model_args": "--model-arg/--model-args", "corruptions": "--corruption", "severities": "--severity"}
    diff = [opt.get(k, "--" + k.replace("_", "-")) for k in config if old.get("config", {}).get(k) != config[k]]
    if diff:
        raise UsageError(f"--resume: this command differs from the study in {str(out)!r} in {', '.join(diff)}; use the same options or another --out")


def runs_of(config: dict[str, Any]) -> list[str]:
    """The open-loop run keys, as the robustness job and the fit name them."""
    return ["clean"] + [f"{c}@{s}" for c in config["corruptions"] for s in config["severities"]]


def validation_scenario(config: dict[str, Any]) -> str:
    """The fit's held-out scenario: a closed-loop scenario when the fit never sees it, else a shipped one."""
    fit = set(config["open_loop_scenarios"])
    pool = [s for s in config["scenarios"] if s in VALIDATION_SCENARIOS] + list(VALIDATION_SCENARIOS)
    return next((s for s in pool if s not in fit), "none")


def estimate_s(config: dict[str, Any], jobs: int) -> dict[str, float]:
    """A rough wall time per stage from :data:`COST` (the model class sets the per-frame cost)."""
    spec, par, runs = config["model"], min(jobs, os.cpu_count() or 1), len(runs_of(config))
    forward = COST["tiny"] if spec.startswith("tiny") else COST["preset"] if spec in PRESETS else COST["plugin"]
    reuse = COST["reuse"] if spec in PRESETS else 1.0  # a preset reuses the image encoding under radar-only corruptions
    per_frame = forward * (1 + sum(len(config["severities"]) * (reuse if get_corruption(c).group == "radar" else 1.0) for c in config["corruptions"]))
    fit_frames = FIT_FRAMES_PER_EPISODE * config["fit_episodes"] * (len(config["open_loop_scenarios"]) + 1)
    horizon = min(config["duration_s"] or 40.0, 40.0)  # most episodes end (success, collision) within 40 s
    episodes = (runs + 1) * len(config["scenarios"]) * config["seeds"]
    return {
        "open_loop": COST["startup"] + config["frames"] * (COST["frame"] + per_frame / par),
        "profiles": 5.0 + COST["fit_frame"] * fit_frames * runs / min(par, runs),
        "closed_loop": COST["suite_startup"] + episodes * (COST["episode_fixed"] + 10 * horizon / COST["steps_per_s"]) / par,
        "report": COST["report"],
    }


def _model_name(out: Path) -> str:
    """The name the robustness run recorded for the model (its key under ``results``)."""
    try:
        return next(iter(json.loads((out / "open_loop" / "summary.json").read_text())["results"]))
    except (OSError, ValueError, KeyError, StopIteration):
        raise FileFormatError(f"{out / 'open_loop' / 'summary.json'} holds no model result; rerun with --resume") from None


def write_suite(out: Path, config: dict[str, Any], name: str) -> Path:
    """OUT/closed_loop/suite.yaml: an oracle cell, the clean profile, one cell per corruption x severity."""
    cells = [{"name": "oracle", "perception": "oracle"}] + [
        {"name": f"{name}-{run}", "perception": "surrogate", "profile": f"measured:{name}:{run}",
         **({} if run == "clean" else {"corruption": run.rpartition("@")[0], "severity": int(run.rpartition("@")[2])})}
        for run in runs_of(config)
    ]  # fmt: skip
    suite = {
        "name": "study", "description": f"closed-loop sweep of {config['model']} through its measured profiles (python -m bevcar.study)",
        "scenarios": config["scenarios"], "seeds": list(range(config["seeds"])), "iou_every": IOU_EVERY, "cells": cells,
    }  # fmt: skip
    path = out / "closed_loop" / "suite.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(suite, sort_keys=False))
    return path


def stage_command(stage: str, out: Path, ns: argparse.Namespace, config: dict[str, Any]) -> list[str]:
    """The CLI command of a stage (built when the stage starts: later stages read earlier outputs)."""
    py, ol, prof = sys.executable, str(out / "open_loop"), str(out / "profiles" / PROFILES_FILE)
    jobs = ["--jobs", str(ns.jobs)] if ns.jobs > 1 else []
    if stage == "open_loop":
        margs = [a for kv in ns.model_arg for a in ("--model-arg", kv)] + (["--model-args", ns.model_args] if ns.model_args else [])
        return [py, "-m", "bevcar.robustness", "--model", config["model"], *margs, "--corruption", ",".join(config["corruptions"]),
                "--severity", ",".join(map(str, config["severities"])), "--frames", str(config["frames"]),
                "--scenarios", ",".join(config["open_loop_scenarios"]), "--out", ol, *jobs]  # fmt: skip
    if stage == "profiles":
        return [py, "-m", "sim.closedloop.surrogate", "fit", "--from", ol, "--model", _model_name(out), "--out", prof,
                "--scenarios", ",".join(config["open_loop_scenarios"]), "--episodes", str(config["fit_episodes"]),
                "--frames-per-episode", str(FIT_FRAMES_PER_EPISODE), "--validate-scenarios", validation_scenario(config),
                "--validate-episodes", "1", *jobs]  # fmt: skip
    if stage == "closed_loop":
        suite = write_suite(out, config, _model_name(out))
        cmd = [py, "-m", "bevcar.suite", str(suite), "--profiles", prof, "--out", str(out / "closed_loop")]
        cmd += ["--duration-s", f"{config['duration_s']:g}"] if config["duration_s"] is not None else []
        return cmd + (["--executor", "ray", "--workers", str(ns.jobs)] if ns.jobs > 1 else [])
    return [py, "-m", "reports", "build", ol, str(out / "closed_loop"), "--out", str(out / "report")]


def command_key(cmd: Sequence[str]) -> list[str]:
    """What must match for a finished stage to count on --resume: not the interpreter, --resume or the parallelism."""
    par = {i for i, a in enumerate(cmd) if a in ("--jobs", "--executor", "--workers")}
    return [a for i, a in enumerate(cmd) if i and a != "--resume" and i not in par and i - 1 not in par]


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def run_stage(stage: str, cmd: list[str], out: Path) -> dict[str, Any]:
    """Run one stage's command, its output to OUT/<stage>/log.txt and the terminal, and record it."""
    folder, shown, log = out / stage, shlex.join(["python", *cmd[1:]]), out / stage / "log.txt"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "stage.json").unlink(missing_ok=True)
    print(f"[study] {stage}: start {_now()}\n[study]   $ {shown}", flush=True)
    started, t0, decode, env = _now(), time.perf_counter(), codecs.getincrementaldecoder("utf-8")("replace"), {**os.environ, "PYTHONUNBUFFERED": "1"}
    with log.open("ab") as fh, subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env) as proc:
        fh.write(f"$ {shown}\n".encode())
        while chunk := os.read(proc.stdout.fileno(), 1 << 16):  # type: ignore[union-attr]
            fh.write(chunk)
            fh.flush()
            print(decode.decode(chunk), end="", flush=True)
    code = proc.returncode
    rec = {"stage": stage, "command": cmd, "command_line": shown, "started": started, "finished": _now(),
           "wall_s": round(time.perf_counter() - t0, 1), "exit_code": code, "log": str(log)}  # fmt: skip
    if code == 0 and stage == "report":
        rec["study_page"] = str(write_study_page(out))
    (folder / "stage.json").write_text(json.dumps(rec, indent=1))
    return rec


def _write_study(out: Path, study: dict[str, Any]) -> None:
    tmp = out / ".study.json.tmp"
    tmp.write_text(json.dumps(study, indent=1))
    tmp.replace(out / "study.json")


def _run(argv: Sequence[str] | None) -> int:
    ns, config = parse_args(argv)
    out, t0 = Path(ns.out), time.perf_counter()
    check_study_folder(out, config, ns.resume)
    est = estimate_s(config, ns.jobs)
    runs, eps = len(runs_of(config)), (len(runs_of(config)) + 1) * len(config["scenarios"]) * config["seeds"]
    print(f"[study] {config['model']}: {config['frames']} frames x {runs} runs open loop, {runs} profiles, "
          f"{runs + 1} cells x {len(config['scenarios'])} scenarios x {config['seeds']} seeds = {eps} episodes closed loop")  # fmt: skip
    print("[study] estimate (CPU, before skipping finished stages): " + ", ".join(f"{s} ~{v / 60:.1f} min" for s, v in est.items())
          + f"; total ~{sum(est.values()) / 60:.0f} min", flush=True)  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    study: dict[str, Any] = {"job": JOB, "format": FORMAT, "config": config, "started": _now(),
                             "estimate_s": {k: round(v) for k, v in est.items()}, "stages": {}, "complete": False}  # fmt: skip
    _write_study(out, study)
    ran = False
    for stage in STAGES:
        cmd = stage_command(stage, out, ns, config)
        prev = json.loads(done.read_text()) if ns.resume and (done := out / stage / "stage.json").is_file() else None
        if not ran and prev and prev.get("exit_code") == 0 and command_key(prev["command"]) == command_key(cmd):
            print(f"[study] {stage}: finished earlier ({prev['wall_s']:.0f} s); skipped", flush=True)
            study["stages"][stage] = {**prev, "skipped": True}
            continue
        if ns.resume and stage in ("open_loop", "closed_loop") and not ran:
            cmd.append("--resume")  # records of a killed run are kept; the CLI checks they match
        rec = study["stages"][stage] = run_stage(stage, cmd, out)
        ran = True
        _write_study(out, study)
        if rec["exit_code"] != 0:
            last = (Path(rec["log"]).read_text(errors="replace").strip().splitlines() or ["no output"])[-1].strip()
            print(f"{PROG}: stage {stage} failed with exit code {rec['exit_code']} ({last[:300]}); see {rec['log']}, "
                  "then rerun the same command with --resume", file=sys.stderr)  # fmt: skip
            return 1
        print(f"[study] {stage}: done in {rec['wall_s']:.0f} s", flush=True)
    outputs = {k: str(out / v) for k, v in OUTPUTS.items()}
    study.update(complete=True, finished=_now(), wall_s=round(time.perf_counter() - t0, 1), outputs=outputs)
    _write_study(out, study)
    walls = ", ".join(f"{s} {r['wall_s']:.0f} s" + (" (earlier)" if r.get("skipped") else "") for s, r in study["stages"].items())
    print(f"[study] done in {study['wall_s']:.0f} s ({walls})\n[study] report: {outputs['report']}; "
          f"study page: {outputs['study_page']} (and .md); record: {out / 'study.json'}")  # fmt: skip
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; bad input prints one ``error:`` line and exits 2, a failed stage exits 1."""
    return run_cli(PROG, lambda: _run(argv))


if __name__ == "__main__":
    raise SystemExit(main())
