"""Every entry point turns bad input into one clear error line and exit status 2.

One table row per bad input: the entry point, its arguments, the expected exit status and a
fragment of the message. Rows run in-process through each CLI's ``main(argv)`` (the gym
environment through a small adapter that applies the same ``run_cli`` rule), and each row also
checks that

* stderr holds no traceback and exactly one ``error:`` line, the last one, holding the fragment
  (argparse's own usage lines may come before it);
* nothing was printed on stdout;
* nothing was written to ``--out`` (inputs are checked before any output is created).

Placeholders in the arguments: ``{in}`` is a folder of prepared bad files (see :func:`inputs`),
``{out}`` a path that does not exist yet. No row starts SUMO or trains: every check happens
before that, so each row takes well under a second once the modules are imported.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from bevcontract.errors import run_cli
from bevcar.robustness import main as robustness_main
from bevcar.suite import main as suite_main
from bevcar.train import main as train_main
from corruptions.__main__ import main as corruptions_main
from reports.__main__ import main as reports_main
from sim.closedloop.env import SumoDriveEnv
from sim.tools.dataset import main as dataset_main
from sim.tools.export_nuscenes import main as export_main
from sim.tools.render import main as render_main

#: Adapter operations for the gym environment rows.
RESET = "reset"  # construct, then reset(seed=0)
CONSTRUCT = "construct"  # construct only
ENV_PROG = "SumoDriveEnv"


def env_main(argv: Sequence[Any]) -> int:
    """``(constructor kwargs, op)``: op is RESET, CONSTRUCT or an action passed to ``step``.

    Actions are validated before the episode state is needed, so the action rows need no SUMO.
    """
    kwargs, op = argv

    def body() -> int:
        env = SumoDriveEnv(**kwargs)
        try:
            if isinstance(op, str) and op == RESET:
                env.reset(seed=0)
            elif not (isinstance(op, str) and op == CONSTRUCT):
                env.step(op)
        finally:
            env.close()
        return 0

    return run_cli(ENV_PROG, body)


ENTRY_POINTS: dict[str, Callable[[Any], int]] = {
    "render": render_main,
    "dataset": dataset_main,
    "export_nuscenes": export_main,
    "corruptions": corruptions_main,
    "train": train_main,
    "reports": reports_main,
    "robustness": robustness_main,
    "suite": suite_main,
    "env": env_main,
}


@dataclass(frozen=True)
class Case:
    """One bad input: ``entry`` called with ``argv`` exits ``code`` and says ``fragment``."""

    id: str
    entry: str
    argv: Any
    fragment: str
    code: int = 2
    #: Why the row is expected to fail today (fix in progress elsewhere); strict xfail.
    pending: str | None = None
    marks: tuple[Any, ...] = field(default=())


def C(id: str, entry: str, argv: Any, fragment: str, pending: str | None = None) -> Case:  # noqa: A002, N802
    return Case(id, entry, argv, fragment, pending=pending)


NAN = float("nan")
#: Rows that need a machine without a GPU (on a GPU machine ``--device cuda`` is valid).
NO_GPU = pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA GPU is visible here")
SUITE = ["smoke", "--out", "{out}"]
ROB = ["--scenarios", "highway", "--frames", "1", "--out", "{out}"]
SPACE = "Box(-1.0, 1.0, (2,), float32)"

CASES: list[Case] = [
    # --- sim.tools.render ------------------------------------------------------------------------
    C("render-no-args", "render", [], "--out"),
    C("render-no-scenario", "render", ["--out", "{out}"], "--scenario"),
    C("render-unknown-scenario", "render", ["--scenario", "nope", "--out", "{out}"], "'nope' not found"),
    C("render-missing-yaml", "render", ["--scenario", "{in}/missing.yaml", "--out", "{out}"], "not found"),
    C("render-bad-yaml", "render", ["--scenario", "{in}/syntax.yaml", "--out", "{out}"], "not valid YAML"),
    C("render-unknown-key", "render", ["--scenario", "{in}/unknown_key.yaml", "--out", "{out}"], "bogus"),
    C("render-empty-yaml", "render", ["--scenario", "{in}/empty.yaml", "--out", "{out}"], "network"),
    C("render-yaml-missing-net", "render", ["--scenario", "{in}/missing_net.yaml", "--out", "{out}"], "not found"),
    C("render-yaml-garbage-net", "render", ["--scenario", "{in}/garbage_net.yaml", "--out", "{out}"], "not a readable SUMO network"),
    C("render-garbage-net-as-scenario", "render", ["--scenario", "{in}/garbage.net.xml", "--out", "{out}"], "not a readable SUMO network"),
    C("render-net-missing", "render", ["--net", "{in}/missing.net.xml", "--out", "{out}"], "network file not found"),
    C("render-net-garbage", "render", ["--net", "{in}/garbage.net.xml", "--out", "{out}"], "not a readable SUMO network"),
    C("render-net-not-a-net", "render", ["--net", "{in}/routes.net.xml", "--out", "{out}"], "no road edges"),
    C("render-net-wrong-suffix", "render", ["--net", "{in}/a_file.txt", "--out", "{out}"], ".net.xml"),
    C("render-net-and-scenario", "render", ["--net", "{in}/garbage.net.xml", "--scenario", "highway", "--out", "{out}"], "not both"),
    C("render-demo-and-scenario", "render", ["--demo", "--scenario", "highway", "--out", "{out}"], "not both"),
    C("render-out-is-file", "render", ["--scenario", "highway", "--out", "{in}/a_file.txt"], "--out"),
    C("render-demo-out-is-file", "render", ["--demo", "--out", "{in}/a_file.txt"], "is a file"),
    C("render-steps-0", "render", ["--demo", "--steps", "0", "--out", "{out}"], "--steps"),
    C("render-every-0", "render", ["--demo", "--every", "0", "--out", "{out}"], "--every"),
    C("render-steps-not-int", "render", ["--demo", "--steps", "x", "--out", "{out}"], "invalid int value"),
    C("render-size-unknown", "render", ["--demo", "--size", "huge", "--out", "{out}"], "invalid choice"),
    # --- sim.tools.dataset -----------------------------------------------------------------------
    C("dataset-no-frames", "dataset", ["--demo", "--out", "{out}"], "--frames"),
    C("dataset-frames-0", "dataset", ["--demo", "--frames", "0", "--out", "{out}"], "--frames must be >= 1"),
    C("dataset-stride-0", "dataset", ["--demo", "--frames", "1", "--stride", "0", "--out", "{out}"], "--stride"),
    C("dataset-warmup-negative", "dataset", ["--demo", "--frames", "1", "--warmup", "-1", "--out", "{out}"], "--warmup"),
    C("dataset-no-scenarios", "dataset", ["--frames", "1", "--out", "{out}"], "--scenarios"),
    C("dataset-empty-scenarios", "dataset", ["--scenarios", ",", "--frames", "1", "--out", "{out}"], "--scenarios is empty"),
    C("dataset-unknown-scenario", "dataset", ["--scenarios", "highway,nope", "--frames", "1", "--out", "{out}"], "'nope' not found"),
    C("dataset-bad-yaml", "dataset", ["--scenarios", "{in}/syntax.yaml", "--frames", "1", "--out", "{out}"], "not valid YAML"),
    C("dataset-garbage-net", "dataset", ["--scenarios", "{in}/garbage.net.xml", "--frames", "1", "--out", "{out}"], "not a readable SUMO network"),
    C("dataset-codec-unknown", "dataset", ["--demo", "--frames", "1", "--image-codec", "gif", "--out", "{out}"], "invalid choice"),
    C("dataset-jpeg-quality-0", "dataset", ["--demo", "--frames", "1", "--image-codec", "jpg", "--jpeg-quality", "0", "--out", "{out}"], "--jpeg-quality"),
    C("dataset-jpeg-quality-101", "dataset", ["--demo", "--frames", "1", "--jpeg-quality", "101", "--out", "{out}"], "--jpeg-quality"),
    C("dataset-out-is-file", "dataset", ["--demo", "--frames", "1", "--out", "{in}/a_file.txt"], "is a file"),
    C("dataset-out-holds-dataset", "dataset", ["--demo", "--frames", "1", "--out", "{in}/dataset"], "--overwrite"),
    C("dataset-frames-not-int", "dataset", ["--demo", "--frames", "two", "--out", "{out}"], "invalid int value"),
    # --- sim.tools.export_nuscenes ---------------------------------------------------------------
    C("export-no-scenario", "export_nuscenes", ["--frames", "1", "--out", "{out}"], "--scenario"),
    C("export-frames-0", "export_nuscenes", ["--scenario", "highway", "--frames", "0", "--out", "{out}"], "--frames"),
    C("export-unknown-scenario", "export_nuscenes", ["--scenario", "nope", "--frames", "1", "--out", "{out}"], "'nope' not found"),
    C("export-bad-yaml", "export_nuscenes", ["--scenario", "{in}/syntax.yaml", "--frames", "1", "--out", "{out}"], "not valid YAML"),
    C("export-garbage-net", "export_nuscenes", ["--scenario", "{in}/garbage.net.xml", "--frames", "1", "--out", "{out}"], "not a readable SUMO network"),
    C("export-location-unknown", "export_nuscenes", ["--scenario", "highway", "--frames", "1", "--location", "mars", "--out", "{out}"], "invalid choice"),
    C("export-condition-unknown", "export_nuscenes", ["--scenario", "highway", "--frames", "1", "--condition", "fog", "--out", "{out}"], "invalid choice"),
    C("export-version-bad", "export_nuscenes", ["--scenario", "highway", "--frames", "1", "--version", "1.0-sim", "--out", "{out}"], "nuScenes version"),
    C("export-version-path", "export_nuscenes", ["--scenario", "highway", "--frames", "1", "--version", "v1.0/../x", "--out", "{out}"], "nuScenes version"),
    C("export-interval-0", "export_nuscenes", ["--scenario", "highway", "--frames", "1", "--keyframe-interval-s", "0", "--out", "{out}"], "--keyframe-interval-s"),
    C("export-warmup-negative", "export_nuscenes", ["--scenario", "highway", "--frames", "1", "--warmup-s", "-1", "--out", "{out}"], "--warmup-s"),
    C("export-jpeg-quality-0", "export_nuscenes", ["--scenario", "highway", "--frames", "1", "--jpeg-quality", "0", "--out", "{out}"], "--jpeg-quality"),
    C("export-out-is-file", "export_nuscenes", ["--scenario", "highway", "--frames", "1", "--out", "{in}/a_file.txt"], "is a file"),
    C("export-out-holds-export", "export_nuscenes", ["--scenario", "highway", "--frames", "1", "--out", "{in}/export"], "--overwrite"),
    # --- python -m corruptions -------------------------------------------------------------------
    C("corruptions-no-command", "corruptions", [], "required"),
    C("corruptions-unknown-command", "corruptions", ["show"], "invalid choice"),
    C("corruptions-list-bad-flag", "corruptions", ["list", "--bogus"], "unrecognized arguments"),
    C("gallery-no-out", "corruptions", ["gallery"], "--out"),
    C("gallery-unknown-name", "corruptions", ["gallery", "--only", "nope", "--out", "{out}"], "unknown corruption 'nope'"),
    C("gallery-unknown-in-list", "corruptions", ["gallery", "--only", "rain,nope", "--out", "{out}"], "unknown corruption 'nope'"),
    C("gallery-unknown-camera-variant", "corruptions", ["gallery", "--only", "camera_crash:CAM_TOP", "--out", "{out}"], "CAM_TOP"),
    C("gallery-camera-unknown", "corruptions", ["gallery", "--camera", "CAM_TOP", "--out", "{out}"], "invalid choice"),
    C("gallery-source-unknown", "corruptions", ["gallery", "--source", "webcam", "--out", "{out}"], "invalid choice"),
    C("gallery-seed-not-int", "corruptions", ["gallery", "--seed", "x", "--out", "{out}"], "invalid int value"),
    C("gallery-frame-missing", "corruptions", ["gallery", "--frame", "{in}/missing.npz", "--out", "{out}"], "does not exist"),
    C("gallery-frame-garbage", "corruptions", ["gallery", "--frame", "{in}/a_file.txt", "--out", "{out}"], "not a frame"),
    C("gallery-out-is-file", "corruptions", ["gallery", "--out", "{in}/a_file.txt"], "is a file"),
    C("gallery-unknown-scenario", "corruptions", ["gallery", "--scenario", "nope", "--out", "{out}"], "'nope' not found"),
    C("gallery-bad-yaml", "corruptions", ["gallery", "--scenario", "{in}/syntax.yaml", "--out", "{out}"], "not valid YAML"),
    C("gallery-yaml-missing-net", "corruptions", ["gallery", "--scenario", "{in}/missing_net.yaml", "--out", "{out}"], "not found"),
    C("gallery-garbage-net", "corruptions", ["gallery", "--scenario", "{in}/garbage.net.xml", "--out", "{out}"], "not a readable SUMO network"),
    C("gallery-scenario-and-frame", "corruptions", ["gallery", "--scenario", "highway", "--frame", "{in}/a_file.txt", "--out", "{out}"], "not both"),
    # --- python -m bevcar.train ------------------------------------------------------------------
    C("train-steps-0", "train", ["--steps", "0", "--out", "{out}"], "--steps"),
    C("train-steps-negative", "train", ["--steps", "-5", "--out", "{out}"], "--steps"),
    C("train-lr-negative", "train", ["--lr", "-1e-3", "--out", "{out}"], "--lr"),
    C("train-lr-0", "train", ["--lr", "0", "--out", "{out}"], "--lr"),
    C("train-lr-nan", "train", ["--lr", "nan", "--out", "{out}"], "--lr"),
    C("train-weight-decay-negative", "train", ["--weight-decay", "-1", "--out", "{out}"], "--weight-decay"),
    C("train-pos-weight-0", "train", ["--vehicle-pos-weight", "0", "--out", "{out}"], "--vehicle-pos-weight"),
    C("train-batch-size-0", "train", ["--batch-size", "0", "--out", "{out}"], "--batch-size"),
    C("train-grad-acc-0", "train", ["--grad-acc", "0", "--out", "{out}"], "--grad-acc"),
    C("train-save-every-0", "train", ["--save-every", "0", "--out", "{out}"], "--save-every"),
    C("train-stop-at-negative", "train", ["--stop-at", "-1", "--out", "{out}"], "--stop-at"),
    C("train-threads-negative", "train", ["--threads", "-2", "--out", "{out}"], "--threads"),
    C("train-seed-negative", "train", ["--seed", "-1", "--out", "{out}"], "--seed"),
    C("train-seed-reaches-eval", "train", ["--seed", "999", "--out", "{out}"], "evaluation seeds"),
    C("train-device-unknown", "train", ["--device", "gpu", "--out", "{out}"], "--device 'gpu'"),
    C("train-device-missing-gpu", "train", ["--device", "cuda:99", "--out", "{out}"], "--device 'cuda:99'"),
    C("train-config-unknown", "train", ["--config", "huge", "--out", "{out}"], "invalid choice"),
    C("train-data-unknown", "train", ["--data", "kitti", "--out", "{out}"], "invalid choice"),
    C("train-nuscenes-no-dataroot", "train", ["--data", "nuscenes", "--out", "{out}"], "--dataroot"),
    C("train-nuscenes-bad-dataroot", "train", ["--data", "nuscenes", "--dataroot", "{in}/missing", "--out", "{out}"], "does not exist"),
    C("train-scenarios-unknown", "train", ["--scenarios", "highway,nope", "--out", "{out}"], "'nope' not found"),
    C("train-scenarios-empty", "train", ["--scenarios", ",", "--out", "{out}"], "--scenarios is empty"),
    C("train-scenarios-bad-yaml", "train", ["--scenarios", "{in}/syntax.yaml", "--out", "{out}"], "not valid YAML"),
    C("train-procedural-pool-0", "train", ["--procedural-networks", "0", "--out", "{out}"], "--procedural-networks"),
    C("train-conditions-unknown", "train", ["--conditions", "fog:1", "--out", "{out}"], "--conditions"),
    C("train-conditions-all-zero", "train", ["--conditions", "day:0,rain:0", "--out", "{out}"], "--conditions"),
    C("train-focal-alpha-out-of-range", "train", ["--map-focal-alpha", "2", "--out", "{out}"], "--map-focal-alpha"),
    C("train-focal-gamma-not-a-number", "train", ["--map-focal-gamma", "x", "--out", "{out}"], "--map-focal-gamma"),
    C("train-init-missing", "train", ["--init", "{in}/missing.pt", "--out", "{out}"], "--init"),
    C("train-init-garbage", "train", ["--init", "{in}/a_file.txt", "--out", "{out}"], "--init"),
    C("train-out-is-file", "train", ["--out", "{in}/a_file.txt"], "is a file"),
    C("train-out-holds-run", "train", ["--out", "{in}/train_run"], "--resume"),
    C("train-resume-without-run", "train", ["--resume", "--out", "{out}"], "no training run"),
    C("train-resume-empty-dir", "train", ["--resume", "--out", "{in}/empty_dir"], "no training run"),
    C("train-export-no-checkpoint", "train", ["--out", "{in}/empty_dir", "--export", "{out}/w.pt"], "train first"),
    C("train-export-missing-run", "train", ["--out", "{in}/missing", "--export", "{out}/w.pt"], "train first"),
    C("train-steps-not-int", "train", ["--steps", "many", "--out", "{out}"], "invalid int value"),
    # --- python -m reports -----------------------------------------------------------------------
    C("reports-no-command", "reports", [], "required"),
    C("reports-build-no-runs", "reports", ["build", "--out", "{out}"], "required"),
    C("reports-build-no-out", "reports", ["build", "{in}/suite_run"], "--out"),
    C("reports-build-missing-dir", "reports", ["build", "{in}/missing", "--out", "{out}"], "no such directory"),
    C("reports-build-empty-dir", "reports", ["build", "{in}/empty_dir", "--out", "{out}"], "not a run directory"),
    C("reports-build-file", "reports", ["build", "{in}/a_file.txt", "--out", "{out}"], "not a directory"),
    C("reports-build-run-json-only", "reports", ["build", "{in}/run_json_only", "--out", "{out}"], "without results"),
    C("reports-build-bad-summary", "reports", ["build", "{in}/bad_summary", "--out", "{out}"], "not valid JSON"),
    C("reports-build-no-episodes", "reports", ["build", "{in}/no_episodes", "--out", "{out}"], "holds no episode"),
    C("reports-build-episode-lacks", "reports", ["build", "{in}/bad_episode", "--out", "{out}"], "episode lacks"),
    C("reports-build-out-is-file", "reports", ["build", "{in}/suite_run", "--no-episode", "--out", "{in}/a_file.txt"], "--out"),
    C("reports-build-mce-unknown", "reports", ["build", "{in}/suite_run", "--mce-baseline", "nope", "--out", "{out}"], "--mce-baseline"),
    C("reports-demo-frames-0", "reports", ["demo", "--frames", "0", "--out", "{out}"], "--frames"),
    C("reports-demo-seeds-negative", "reports", ["demo", "--seeds", "-1", "--out", "{out}"], "--seeds"),
    C("reports-demo-out-is-file", "reports", ["demo", "--out", "{in}/a_file.txt"], "is a file"),
    # --- python -m bevcar.robustness (rows that behave today) -------------------------------------
    C("robustness-corruption-unknown", "robustness", ["--corruption", "nope", *ROB], "--corruption"),
    C("robustness-severity-0", "robustness", ["--severity", "0", *ROB], "severities run from 1 to 5"),
    C("robustness-severity-6", "robustness", ["--severity", "6", *ROB], "severities run from 1 to 5"),
    C("robustness-severity-x", "robustness", ["--severity", "x", *ROB], "--severity 'x'"),
    C("robustness-model-unknown", "robustness", ["--model", "huge", *ROB], "--model 'huge'"),
    C("robustness-checkpoint-missing", "robustness", ["--checkpoint", "{in}/missing.pt", *ROB], "does not exist"),
    C("robustness-checkpoint-two-models", "robustness", ["--model", "tiny,tiny-camera-only", "--checkpoint", "{in}/a_file.txt", *ROB], "exactly one --model"),
    C("robustness-frames-0", "robustness", ["--scenarios", "highway", "--frames", "0", "--out", "{out}"], "--frames"),
    C("robustness-nuscenes-no-dataroot", "robustness", ["--data", "nuscenes", "--frames", "1", "--out", "{out}"], "--dataroot"),
    C("robustness-nuscenes-with-scenarios", "robustness", ["--data", "nuscenes", *ROB], "do not apply to --data nuscenes"),
    C("robustness-scenarios-unknown", "robustness", ["--frames", "1", "--scenarios", "nope", "--out", "{out}"], "'nope' not found"),
    C("robustness-scenarios-bad-yaml", "robustness", ["--frames", "1", "--scenarios", "{in}/syntax.yaml", "--out", "{out}"], "not valid YAML"),
    C("robustness-shard-bad", "robustness", ["--shard", "x", *ROB], "--shard"),
    C("robustness-shard-out-of-range", "robustness", ["--shard", "2/2", *ROB], "0 <= K < N"),
    C("robustness-corruption-empty", "robustness", ["--corruption", ",", *ROB], "names no corruption"),
    C("robustness-corruption-alias-twice", "robustness", ["--corruption", "night,low_light", *ROB], "twice"),
    C("robustness-scenarios-empty", "robustness", ["--scenarios", ",", "--frames", "1", "--out", "{out}"], "names no scenario"),
    C("robustness-scenarios-net-file", "robustness", ["--scenarios", "{in}/garbage.net.xml", "--frames", "1", "--out", "{out}"], "pass it with --net"),
    C("robustness-model-empty", "robustness", ["--model", ",", *ROB], "names no model"),
    C("robustness-model-twice", "robustness", ["--model", "tiny,tiny", *ROB], "more than once"),
    C("robustness-severity-reversed", "robustness", ["--severity", "3-1", *ROB], "is empty"),
    C("robustness-seed-negative", "robustness", ["--seed", "-87500", *ROB], "use 0..999999"),
    C("robustness-seed-huge", "robustness", ["--seed", "4294967296", *ROB], "use 0..999999"),
    C("robustness-device-unknown", "robustness", ["--device", "foo", *ROB], "--device 'foo'"),
    C("robustness-device-missing-gpu", "robustness", ["--device", "cuda:99", *ROB], "--device 'cuda:99'"),
    C("robustness-baseline-missing", "robustness", ["--baseline", "{in}/missing.json", *ROB], "does not exist"),
    C("robustness-baseline-not-json", "robustness", ["--baseline", "{in}/a_file.txt", *ROB], "is not JSON"),
    C("robustness-baseline-no-results", "robustness", ["--baseline", "{in}/run_json_only/run.json", *ROB], "has no results"),
    C("robustness-baseline-lacks-corruption", "robustness", ["--corruption", "snow", "--severity", "2", "--baseline", "{in}/baseline.json", *ROB], "lacks ['snow@2']"),
    C("robustness-checkpoint-text", "robustness", ["--checkpoint", "{in}/a_file.txt", *ROB], "not a PyTorch checkpoint"),
    C("robustness-checkpoint-folder", "robustness", ["--checkpoint", "{in}/empty_dir", *ROB], "is a folder"),
    C("robustness-net-missing", "robustness", ["--net", "{in}/missing.net.xml", "--frames", "1", "--out", "{out}"], "network file not found"),
    C("robustness-net-garbage", "robustness", ["--net", "{in}/garbage.net.xml", "--frames", "1", "--out", "{out}"], "not a readable SUMO network"),
    C("robustness-net-not-a-net", "robustness", ["--net", "{in}/routes.net.xml", "--frames", "1", "--out", "{out}"], "no road edges"),
    C("robustness-net-wrong-suffix", "robustness", ["--net", "{in}/a_file.txt", "--frames", "1", "--out", "{out}"], ".net.xml"),
    C("robustness-preset-and-corruption", "robustness", ["--preset", "robobev", "--corruption", "night", *ROB], "drop --corruption"),
    C("robustness-preset-unknown", "robustness", ["--preset", "nuscenes-c", *ROB], "invalid choice"),
    C("robustness-conditions-unknown", "robustness", ["--conditions", "fog", *ROB], "--conditions ['fog']"),
    C("robustness-frames-all-on-sim", "robustness", ["--scenarios", "highway", "--frames", "all", "--out", "{out}"], "'all' only with --data nuscenes"),
    C("robustness-nuscenes-bad-dataroot", "robustness", ["--data", "nuscenes", "--dataroot", "{in}/missing", "--frames", "1", "--out", "{out}"], "does not exist"),
    C("robustness-nuscenes-no-version", "robustness", ["--data", "nuscenes", "--dataroot", "{in}/empty_dir", "--frames", "1", "--out", "{out}"], "version 'v1.0-trainval' not found"),
    C("robustness-out-is-file", "robustness", ["--scenarios", "highway", "--frames", "1", "--out", "{in}/a_file.txt"], "is a file"),
    C("robustness-resume-foreign-records", "robustness", ["--resume", *ROB[:-1], "{in}/foreign_run"], "not python -m bevcar.robustness records"),
    C("robustness-out-holds-run", "robustness", [*ROB[:-1], "{in}/robustness_run"], "pass --resume"),
    C("robustness-resume-differs", "robustness", ["--resume", "--scenarios", "highway", "--frames", "2", "--out", "{in}/robustness_run"], "differs from the run"),
    C("robustness-resume-other-job", "robustness", ["--resume", *ROB[:-1], "{in}/other_job_run"], "holds a bevcar.suite run"),
    Case("robustness-device-cuda-without-gpu", "robustness", ["--device", "cuda", *ROB], "no CUDA GPU is visible", marks=(NO_GPU,)),
    Case("train-device-cuda-without-gpu", "train", ["--device", "cuda", "--out", "{out}"], "no CUDA GPU is visible", marks=(NO_GPU,)),
    # --- python -m corruptions export ------------------------------------------------------------
    C("export-c-no-args", "corruptions", ["export"], "required"),
    C("export-c-dataroot-missing", "corruptions", ["export", "--dataroot", "{in}/missing", "--version", "v1.0-sim", "--out", "{out}", "--corruption", "snow", "--severity", "1"], "is not a folder"),
    C("export-c-version-missing", "corruptions", ["export", "--dataroot", "{in}/empty_dir", "--version", "v1.0-sim", "--out", "{out}", "--corruption", "snow", "--severity", "1"], "lacks the tables"),
    C("export-c-corruption-unknown", "corruptions", ["export", "--dataroot", "{in}/empty_dir", "--version", "v1.0-sim", "--out", "{out}", "--corruption", "nope", "--severity", "1"], "unknown corruption 'nope'"),
    C("export-c-severity-6", "corruptions", ["export", "--dataroot", "{in}/empty_dir", "--version", "v1.0-sim", "--out", "{out}", "--corruption", "snow", "--severity", "6"], "severity 6 out of range"),
    C("export-c-severity-x", "corruptions", ["export", "--dataroot", "{in}/empty_dir", "--version", "v1.0-sim", "--out", "{out}", "--corruption", "snow", "--severity", "x"], "--severity 'x'"),
    C("export-c-seed-negative", "corruptions", ["export", "--dataroot", "{in}/empty_dir", "--version", "v1.0-sim", "--out", "{out}", "--corruption", "snow", "--severity", "1", "--seed", "-1"], "--seed"),
    C("export-c-out-inside-dataroot", "corruptions", ["export", "--dataroot", "{in}/nusc_tables", "--version", "v1.0-sim", "--out", "{in}/nusc_tables/copy", "--corruption", "snow", "--severity", "1"], "overlaps --dataroot"),
    C("export-c-out-not-empty", "corruptions", ["export", "--dataroot", "{in}/nusc_tables", "--version", "v1.0-sim", "--out", "{in}/dataset", "--corruption", "snow", "--severity", "1"], "is not empty"),
    C("export-c-out-is-file", "corruptions", ["export", "--dataroot", "{in}/nusc_tables", "--version", "v1.0-sim", "--out", "{in}/a_file.txt", "--corruption", "snow", "--severity", "1"], "is a file"),
    # --- seeds of the other tools ----------------------------------------------------------------
    C("render-seed-negative", "render", ["--demo", "--seed", "-1", "--out", "{out}"], "--seed"),
    C("dataset-seed-negative", "dataset", ["--demo", "--frames", "1", "--seed", "-3", "--out", "{out}"], "--seed"),
    C("dataset-demo-and-scenarios", "dataset", ["--demo", "--scenarios", "highway", "--frames", "1", "--out", "{out}"], "not both"),
    C("export-seed-negative", "export_nuscenes", ["--scenario", "highway", "--frames", "1", "--seed", "-1", "--out", "{out}"], "--seed"),
    C("gallery-seed-negative", "corruptions", ["gallery", "--seed", "-1", "--out", "{out}"], "--seed"),
    C("reports-demo-seeds-0", "reports", ["demo", "--seeds", "0", "--out", "{out}"], "--seeds"),
    C("train-lr-string", "train", ["--lr", "fast", "--out", "{out}"], "invalid float value"),
    C("train-weight-decay-nan", "train", ["--weight-decay", "nan", "--out", "{out}"], "--weight-decay"),
    C("train-init-folder", "train", ["--init", "{in}/empty_dir", "--out", "{out}"], "--init"),
    # --- python -m bevcar.suite ------------------------------------------------------------------
    C("suite-no-args", "suite", [], "required"),
    C("suite-unknown", "suite", ["nope", "--out", "{out}"], "'nope' not found"),
    C("suite-bad-yaml", "suite", ["{in}/syntax.yaml", "--out", "{out}"], "not valid YAML"),
    C("suite-unknown-scenario", "suite", ["{in}/suite_unknown.yaml", "--out", "{out}"], "'nope' not found"),
    C("suite-scenario-bad-yaml", "suite", ["{in}/suite_bad_scenario.yaml", "--out", "{out}"], "not valid YAML"),
    C("suite-scenario-missing-net", "suite", ["{in}/suite_missing_net.yaml", "--out", "{out}"], "not found"),
    C("suite-perception-unknown", "suite", [*SUITE, "--perception", "lidar"], "unknown perception"),
    C("suite-severity-0", "suite", [*SUITE, "--severity", "0"], "--severity"),
    C("suite-severity-6", "suite", [*SUITE, "--severity", "6"], "--severity"),
    C("suite-severity-x", "suite", [*SUITE, "--severity", "x"], "--severity"),
    C("suite-seeds-0", "suite", [*SUITE, "--seeds", "0"], "--seeds"),
    C("suite-executor-unknown", "suite", [*SUITE, "--executor", "mpi"], "unknown executor"),
    C("suite-perception-every-0", "suite", [*SUITE, "--perception-every", "0"], "--perception-every"),
    C("suite-profile-unknown", "suite", [*SUITE, "--profile", "lidar"], "profile"),
    C("suite-checkpoint-missing", "suite", [*SUITE, "--perception", "network", "--checkpoint", "{in}/missing.pt"], "checkpoint not found"),
    C("suite-corruption-unknown", "suite", [*SUITE, "--perception", "network", "--corruption", "nope"], "nope"),
    C("suite-corruption-surrogate", "suite", [*SUITE, "--perception", "surrogate", "--corruption", "snow"], "surrogate"),
    C("suite-corruption-seed-negative", "suite", [*SUITE, "--corruption-seed", "-1"], "--corruption-seed"),
    # --- the gym environment (sim.closedloop.env) ------------------------------------------------
    C("env-perception-unknown", "env", [{"perception": "lidar"}, CONSTRUCT], "unknown perception 'lidar'"),
    C("env-perception-network-by-name", "env", [{"perception": "network"}, CONSTRUCT], "ModelProvider"),
    C("env-observation-unknown", "env", [{"observation": "pixels"}, CONSTRUCT], "observation"),
    C("env-action-mode-unknown", "env", [{"action": "throttle"}, CONSTRUCT], "'steer' or 'curvature'"),
    C("env-perception-every-0", "env", [{"perception_every": 0}, CONSTRUCT], "perception_every"),
    C("env-render-mode-unknown", "env", [{"render_mode": "human"}, CONSTRUCT], "render_mode"),
    C("env-corruption-not-stream", "env", [{"corruption": "rain"}, CONSTRUCT], "CorruptionStream"),
    C("env-image-size-unknown", "env", [{"observation": "sensors", "image_size": "huge"}, CONSTRUCT], "image_size"),
    C("env-scenario-unknown", "env", [{"scenario": "nope"}, RESET], "'nope' not found"),
    C("env-scenario-bad-yaml", "env", [{"scenario": "{in}/syntax.yaml"}, RESET], "not valid YAML"),
    C("env-scenario-missing-net", "env", [{"scenario": "{in}/missing_net.yaml"}, RESET], "not found"),
    C("env-highway-env-unknown", "env", [{"scenario": "highway-env:nope"}, RESET], "nope"),
    C("env-action-nan", "env", [{}, [NAN, 0.0]], SPACE),
    C("env-action-inf", "env", [{}, np.array([0.0, np.inf], np.float32)], "finite"),
    C("env-action-shape-3", "env", [{}, [0.1, 0.0, 0.0]], SPACE),
    C("env-action-shape-1x2", "env", [{}, [[0.1, 0.0]]], "shape (1, 2)"),
    C("env-action-scalar", "env", [{}, 0.5], SPACE),
    C("env-action-string", "env", [{}, "accelerate"], SPACE),
    C("env-action-none", "env", [{}, None], SPACE),
    C("env-action-dict", "env", [{}, {"accel": 1.0}], SPACE),
    # --- one run folder, one job and one configuration; no empty --out ---------------------------
    C("suite-rerun-without-resume", "suite", ["smoke", "--out", "{in}/suite_run"], "already holds a suite run"),
    C("suite-into-robustness-run", "suite", ["smoke", "--out", "{in}/robustness_run"], "holds a bevcar.robustness run"),
    C("suite-into-report", "suite", ["smoke", "--out", "{in}/report_dir"], "holds a reports run"),
    C("suite-resume-other-duration", "suite", ["smoke", "--resume", "--duration-s", "4", "--out", "{in}/suite_8s"], "other ['duration_s']"),
    C("suite-resume-other-severity", "suite", ["smoke", "--perception", "surrogate", "--corruption", "night", "--severity", "5", "--duration-s", "8", "--resume", "--out", "{in}/suite_night3"], "night@3 stopped_vehicle seed 1, which this command does not run"),
    C("suite-resume-episode-outside", "suite", ["smoke", "--resume", "--duration-s", "8", "--out", "{in}/suite_outside"], "which this command does not run"),
    C("robustness-into-suite-run", "robustness", [*ROB[:-1], "{in}/suite_run"], "holds a bevcar.suite run"),
    C("robustness-into-report", "robustness", [*ROB[:-1], "{in}/report_dir"], "holds a reports run"),
    C("robustness-run-json-unreadable", "robustness", [*ROB[:-1], "{in}/run_json_broken"], "holds a unreadable run.json run"),
    C("reports-build-into-robustness-run", "reports", ["build", "{in}/suite_run", "--out", "{in}/robustness_run"], "holds a bevcar.robustness run"),
    C("reports-build-into-suite-run", "reports", ["build", "{in}/suite_run", "--out", "{in}/suite_run"], "holds a bevcar.suite run"),
    C("reports-build-from-report", "reports", ["build", "{in}/report_dir", "--out", "{out}"], "a report folder, not a run"),
    C("suite-cell-severity-7", "suite", ["{in}/cell_sev7.yaml", "--out", "{out}"], "severity must be in 1..5, got 7"),
    C("suite-cell-severity-text", "suite", ["{in}/cell_sev_text.yaml", "--out", "{out}"], "severity must be an integer in 1..5, got 'high'"),
    C("suite-cell-oracle-corruption", "suite", ["{in}/cell_oracle_corrupt.yaml", "--out", "{out}"], "an oracle cell reads the ground truth"),
    C("suite-cell-severity-alone", "suite", ["{in}/cell_sev_alone.yaml", "--out", "{out}"], "severity without a corruption"),
    C("suite-cell-unknown-model", "suite", ["{in}/cell_model_nope.yaml", "--out", "{out}"], "--model 'nope' is unknown"),
    C("suite-cell-missing-checkpoint", "suite", ["{in}/cell_ckpt_missing.yaml", "--out", "{out}"], "does not exist"),
    C("suite-cell-perception-every-0", "suite", ["{in}/cell_every0.yaml", "--out", "{out}"], "perception_every must be in 1..1000"),
    C("suite-iou-every-0", "suite", ["{in}/iou_every0.yaml", "--out", "{out}"], "iou_every must be in 1..100000, got 0"),
    C("suite-duration-nan", "suite", ["{in}/duration_nan.yaml", "--out", "{out}"], "duration_s must be seconds in (0, 86400], got nan"),
    C("suite-duration-negative", "suite", ["smoke", "--duration-s", "-3", "--out", "{out}"], "--duration-s must be seconds"),
    C("suite-oracle-with-corruption", "suite", ["smoke", "--corruption", "night", "--out", "{out}"], "does nothing with --perception oracle"),
    C("robustness-jobs-too-many", "robustness", ["--jobs", "4096", *ROB], "more than the"),
    C("suite-workers-too-many", "suite", ["smoke", "--executor", "ray", "--workers", "4096", "--out", "{out}"], "more than the"),
    C("robustness-out-dangling-link", "robustness", [*ROB[:-1], "{in}/dangling"], "is a dangling symbolic link"),
    C("robustness-out-link-loop", "robustness", [*ROB[:-1], "{in}/loop_a/run"], "is a symbolic link loop"),
    C("robustness-out-name-too-long", "robustness", [*ROB[:-1], "{in}/" + "n" * 300], "file systems allow 255"),
    C("suite-out-dangling-link", "suite", ["smoke", "--out", "{in}/dangling"], "is a dangling symbolic link"),
    C("train-out-link-loop", "train", ["--out", "{in}/loop_a"], "is a symbolic link loop"),
    C("reports-out-name-too-long", "reports", ["build", "{in}/suite_run", "--out", "{in}/" + "n" * 300], "file systems allow 255"),
    C("robustness-dataroot-with-sim", "robustness", ["--dataroot", "{in}", *ROB], "--dataroot: only used with --data nuscenes"),
    C("robustness-split-with-sim", "robustness", ["--split", "val", "--version", "v1.0-mini", *ROB], "--version --split: only used with --data nuscenes"),
    C("suite-workers-without-ray", "suite", ["smoke", "--workers", "2", "--out", "{out}"], "--workers: only used with --executor ray"),
    C("suite-address-without-ray", "suite", ["smoke", "--address", "auto", "--out", "{out}"], "--address: only used with --executor ray"),
    C("suite-isolate-without-ray", "suite", ["smoke", "--isolate", "--out", "{out}"], "--isolate: only used with --executor ray"),
    C("suite-model-with-oracle", "suite", ["smoke", "--model", "tiny", "--out", "{out}"], "--model: only used with --perception network, not oracle"),
    C("suite-checkpoint-with-surrogate", "suite", ["smoke", "--perception", "surrogate", "--checkpoint", "{in}/a_file.txt", "--out", "{out}"], "--checkpoint: only used with --perception network"),
    C("suite-profile-with-network", "suite", ["smoke", "--perception", "network", "--profile", "camera-only", "--out", "{out}"], "--profile: only used with --perception surrogate, not network"),
    C("robustness-out-empty", "robustness", [*ROB[:-1], ""], "is empty"),
    C("suite-out-empty", "suite", ["smoke", "--out", ""], "is empty"),
    C("train-out-empty", "train", ["--out", ""], "is empty"),
    C("reports-build-out-empty", "reports", ["build", "{in}/suite_run", "--out", ""], "is empty"),
    C("reports-demo-out-empty", "reports", ["demo", "--out", " "], "is empty"),
    C("gallery-out-empty", "corruptions", ["gallery", "--out", ""], "is empty"),
    C("export-c-out-empty", "corruptions", ["export", "--dataroot", "{in}/nusc_tables", "--version", "v1.0-sim", "--out", "", "--corruption", "snow", "--severity", "1"], "is empty"),
    C("render-out-empty", "render", ["--scenario", "highway", "--out", ""], "empty path"),
    C("dataset-out-empty", "dataset", ["--scenario", "highway", "--out", ""], "empty path"),
    C("export-nuscenes-out-empty", "export_nuscenes", ["--scenario", "highway", "--frames", "1", "--out", ""], "empty path"),
]


# --- prepared inputs -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of bad (and a few good) inputs the rows refer to as ``{in}``."""
    d = tmp_path_factory.mktemp("bad_inputs")
    (d / "a_file.txt").write_text("not a folder, not a network, not a frame\n")
    (d / "empty_dir").mkdir()
    (d / "syntax.yaml").write_text("network: [unclosed\n")
    (d / "empty.yaml").write_text("")
    (d / "unknown_key.yaml").write_text("network: {file: garbage.net.xml}\nbogus: 1\n")
    (d / "missing_net.yaml").write_text("network: {file: nowhere.net.xml}\n")
    (d / "garbage.net.xml").write_text("this is not XML at all\n")
    (d / "garbage_net.yaml").write_text("network: {file: garbage.net.xml}\n")
    (d / "routes.net.xml").write_text('<?xml version="1.0"?>\n<routes></routes>\n')
    (d / "suite_unknown.yaml").write_text("scenarios: [highway, nope]\n")
    (d / "suite_bad_scenario.yaml").write_text("scenarios: [syntax.yaml]\n")
    (d / "suite_missing_net.yaml").write_text("scenarios: [missing_net.yaml]\n")
    # output folders that already hold results
    (d / "dataset").mkdir()
    (d / "dataset" / "index.json").write_text("{}")
    (d / "export" / "v1.0-sim").mkdir(parents=True)
    (d / "train_run").mkdir()
    (d / "train_run" / "log.jsonl").write_text(json.dumps({"step": 1, "loss": 1.0}) + "\n")
    # run folders for reports
    (d / "run_json_only").mkdir()
    (d / "run_json_only" / "run.json").write_text("{}")
    (d / "bad_summary").mkdir()
    (d / "bad_summary" / "summary.json").write_text("{not json")
    (d / "no_episodes").mkdir()
    (d / "no_episodes" / "episodes.jsonl").write_text("")
    (d / "bad_episode").mkdir()
    (d / "bad_episode" / "episodes.jsonl").write_text(json.dumps({"scenario": "highway"}) + "\n")
    (d / "suite_run").mkdir()
    episode = {"scenario": "highway", "seed": 0, "perception": "oracle", "status": "ok"}
    (d / "suite_run" / "episodes.jsonl").write_text(json.dumps(episode) + "\n")
    # robustness inputs: a baseline summary, run folders of this job, another job and foreign records
    (d / "baseline.json").write_text(json.dumps({"results": {"tiny": {"clean": {}, "night@3": {}}}}))
    (d / "foreign_run").mkdir()
    (d / "foreign_run" / "records.jsonl").write_text(json.dumps({"step": 1, "loss": 0.5}) + "\n")
    (d / "other_job_run").mkdir()
    (d / "other_job_run" / "run.json").write_text(json.dumps({"job": "bevcar.suite"}))
    (d / "robustness_run").mkdir()
    (d / "robustness_run" / "run.json").write_text(json.dumps({"job": "bevcar.robustness", "format": 2, "frames": 1}))
    rec = {"model": "tiny", "run": "clean", "frame_index": 0, "sums": {}}
    (d / "robustness_run" / "records.jsonl").write_text(json.dumps(rec) + "\n")
    # links: dangling, and a loop
    (d / "dangling").symlink_to(d / "nowhere")
    (d / "loop_a").symlink_to(d / "loop_b")
    (d / "loop_b").symlink_to(d / "loop_a")
    # sweep suites with one bad cell
    head = "name: t\nscenarios: [highway]\nseeds: [0]\nduration_s: 2\n"
    for name, cell in {
        "cell_sev7": "{name: a, perception: surrogate, corruption: night, severity: 7}",
        "cell_sev_text": "{name: a, perception: surrogate, corruption: night, severity: high}",
        "cell_oracle_corrupt": "{name: a, perception: oracle, corruption: nope}",
        "cell_sev_alone": "{name: a, perception: surrogate, severity: 3}",
        "cell_model_nope": "{name: a, perception: network, model: nope}",
        "cell_ckpt_missing": "{name: a, perception: network, model: tiny, checkpoint: missing.pt}",
        "cell_every0": "{name: a, perception: surrogate, perception_every: 0}",
    }.items():
        (d / f"{name}.yaml").write_text(f"{head}cells:\n  - {cell}\n")
    (d / "iou_every0.yaml").write_text("name: t\nscenarios: [highway]\nseeds: [0]\niou_every: 0\n")
    (d / "duration_nan.yaml").write_text("name: t\nscenarios: [highway]\nseeds: [0]\nduration_s: .nan\ncells:\n  - {name: o}\n")
    # suite runs to resume with other options, and a report folder
    from bevcar.episodes.cells import build_specs  # noqa: PLC0415
    from bevcar.episodes.spec import spec_identity  # noqa: PLC0415
    from bevcar.suite import _parser  # noqa: PLC0415

    def suite_dir(name: str, argv: list[str], scenario: str | None = None) -> None:
        spec = build_specs(_parser().parse_args(["smoke", *argv, "--out", "x"]))[-1]
        rec = {"scenario": scenario or spec.scenario, "seed": spec.seed, "perception": spec.perception, "cell": spec.label,
               "status": "ok", "spec": spec_identity(spec)}  # fmt: skip
        (d / name).mkdir()
        (d / name / "episodes.jsonl").write_text(json.dumps(rec) + "\n")

    suite_dir("suite_8s", ["--duration-s", "8"])
    suite_dir("suite_night3", ["--perception", "surrogate", "--corruption", "night", "--severity", "3", "--duration-s", "8"])
    suite_dir("suite_outside", ["--duration-s", "8"], scenario="cut_in")
    (d / "report_dir").mkdir()
    (d / "report_dir" / "run.json").write_text(json.dumps({"job": "reports"}))
    (d / "report_dir" / "index.html").write_text("<html></html>")
    (d / "run_json_broken").mkdir()
    (d / "run_json_broken" / "run.json").write_text("{not json")
    # a nuScenes-shaped version folder (tables only) for the export's output checks
    (d / "nusc_tables" / "v1.0-sim").mkdir(parents=True)
    for table in ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor"):
        (d / "nusc_tables" / "v1.0-sim" / f"{table}.json").write_text("[]")
    return d


def _fill(value: Any, mapping: dict[str, str]) -> Any:
    """Replace ``{in}`` / ``{out}`` in strings, lists and dict values."""
    if isinstance(value, str):
        for key, path in mapping.items():
            value = value.replace("{" + key + "}", path)
        return value
    if isinstance(value, list):
        return [_fill(v, mapping) for v in value]
    if isinstance(value, dict):
        return {k: _fill(v, mapping) for k, v in value.items()}
    return value


def _param(case: Case) -> Any:
    marks = list(case.marks)
    if case.pending:
        marks.append(pytest.mark.xfail(strict=True, reason=case.pending))
    return pytest.param(case, id=case.id, marks=marks)


def test_table_is_large_and_ids_are_unique() -> None:
    assert len(CASES) >= 90
    assert len({c.id for c in CASES}) == len(CASES)
    assert {c.entry for c in CASES} == set(ENTRY_POINTS)


@pytest.mark.parametrize("case", [_param(c) for c in CASES])
def test_bad_input(case: Case, inputs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    argv = _fill(case.argv, {"in": str(inputs), "out": str(out)})
    try:
        code = ENTRY_POINTS[case.entry](argv)
    except SystemExit as exc:  # argparse's own errors
        code = exc.code if isinstance(exc.code, int) else 1
    captured = capsys.readouterr()
    err_lines = [line for line in captured.err.splitlines() if line.strip()]
    assert code == case.code, f"exit {code}, stderr:\n{captured.err}"
    assert "Traceback" not in captured.err
    error_lines = [line for line in err_lines if "error:" in line]
    assert len(error_lines) == 1 and error_lines[0] == err_lines[-1], captured.err
    assert case.fragment in error_lines[0], error_lines[0]
    assert captured.out == "", f"stdout on a bad input: {captured.out!r}"
    assert not out.exists(), f"{out} was created although the input was refused"


@pytest.mark.parametrize(
    ("env", "fragment"),
    [
        ({"WORLD_SIZE": "2", "RANK": "0"}, "this is not a distributed launch"),
        ({"WORLD_SIZE": "two"}, "must be integers"),
        ({"WORLD_SIZE": "2", "RANK": "5", "MASTER_ADDR": "localhost", "MASTER_PORT": "29500"}, "RANK must be in 0..WORLD_SIZE-1"),
    ],
)
def test_distributed_variables_without_a_launch(
    env: dict[str, str], fragment: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    assert train_main(["--steps", "1", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and fragment in err, err
    assert not (tmp_path / "out").exists()


def test_nan_action_leaves_the_ego_as_it_was() -> None:
    """Through gym.make, after a real reset: a NaN action raises and the world does not step."""
    env = gym.make("sim.closedloop.env:bevcar/SumoDrive-v0", scenario="highway", duration_s=5.0)
    try:
        _, info = env.reset(seed=0)
        speed = info["speed_mps"]
        with pytest.raises(ValueError, match=r"action space Box"):
            env.step(np.array([NAN, 0.0], np.float32))
        _, _, _, _, info2 = env.step(np.zeros(2, np.float32))
        assert math.isfinite(info2["speed_mps"])
        assert abs(info2["speed_mps"] - speed) < 1.0  # one 0.1 s step at zero acceleration
        assert math.isclose(info2["time_s"] - info["time_s"], 0.1, abs_tol=1e-6)
    finally:
        env.close()
