"""Bad scenario files, cache folders and gym-environment arguments are refused before work starts.

One table row per bad input, each with what it must raise (an exception type, or exit status 2
for a CLI row) and a fragment of the one-line message. CLI rows run ``python -m sim.tools.render
--scenario BAD.yaml --steps 1 --out DIR`` in-process through its ``main(argv)`` and check that
stderr is exactly one ``error:`` line, stdout is empty and ``--out`` was not created. No row starts
SUMO: the rows that need the network (lanes, positions) build the small ``cross`` network once
into this module's cache folder.

The separate tests below the table run the few checks that need an episode: ``step`` after the
episode ended, gymnasium's ``check_env`` and a ``gym.make`` episode with warnings as errors.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import scenarios
from bevcontract.errors import ScenarioError, UsageError
from scenarios import load_scenario, suite_seeds
from scenarios.build import cache_dir
from scenarios.demand import write_demand
from scenarios.procedural import procedural_scenario
from sim.closedloop.env import ENV_ID, EpisodeEndedError, SumoDriveEnv
from sim.tools.render import main as render_main

NETS = Path(scenarios.SCENARIO_DIR) / "nets"
#: The cross network: edge WC is 293.3 m long with 3 lanes (a sidewalk and two car lanes).
BASE = (
    f"network:\n  plain: {{nodes: {NETS / 'cross.nod.xml'}, edges: {NETS / 'cross.edg.xml'}}}\n"
)
ROUTE = "ego: {route: [WC, CE]}\n"

#: Bad scenario files by name: the text after the network (bytes are written as they are).
YAMLS: dict[str, str | bytes] = {
    "duration_nan": ROUTE + "duration_s: .nan\n",
    "duration_inf": ROUTE + "duration_s: .inf\n",
    "duration_negative": ROUTE + "duration_s: -5\n",
    "duration_zero": ROUTE + "duration_s: 0\n",
    "duration_a_year": ROUTE + "duration_s: 31536000\n",
    "duration_text": ROUTE + "duration_s: ten\n",
    "step_nan": ROUTE + "step_length_s: .nan\n",
    "step_longer_than_duration": ROUTE + "duration_s: 0.5\nstep_length_s: 1.0\n",
    "five_million_vehicles": ROUTE + "demand: {initial_vehicles: 5000000}\n",
    "period_too_short": ROUTE + "duration_s: 3600\ndemand: {period_s: 0.001}\n",
    "pedestrians_too_many": ROUTE + "duration_s: 3600\ndemand: {pedestrian_period_s: 0.001}\n",
    "density_too_high": ROUTE + "demand: {initial_per_lane_km: 1000000}\n",
    "flow_too_dense": ROUTE + "demand: {flows: [{from: WC, to: CE, vehs_per_hour: 1.0e+9}]}\n",
    "event_after_end": ROUTE + "duration_s: 10\nevents: [{kind: spawn_lead, at_s: 50}]\n",
    "event_range_past_end": ROUTE + "duration_s: 10\nevents: [{kind: spawn_lead, at_s: [5, 50]}]\n",
    "event_at_end": ROUTE + "duration_s: 10\nevents: [{kind: spawn_lead, at_s: 10}]\n",
    "event_time_nan": ROUTE + "events: [{kind: spawn_lead, at_s: .nan}]\n",
    "event_gap_inf": ROUTE + "events: [{kind: spawn_lead, at_s: 1, gap_m: .inf}]\n",
    "duplicate_top_key": ROUTE + "duration_s: 10\nduration_s: 20\n",
    "duplicate_nested_key": ROUTE + "demand:\n  period_s: 2\n  period_s: 3\n",
    "stopped_past_edge": ROUTE + "events: [{kind: stopped_vehicle, at_s: 1, edge: WC, pos_m: 5000}]\n",
    "spawn_range_past_edge": ROUTE
    + "events: [{kind: spawn_vehicle, at_s: 1, edge: WC, lane: 1, pos_m: [0, 9999]}]\n",
    "stopped_lane_missing": ROUTE + "events: [{kind: stopped_vehicle, at_s: 1, edge: WC, lane: 7}]\n",
    "spawn_lane_range_missing": ROUTE + "events: [{kind: spawn_vehicle, at_s: 1, edge: CE, lane: [1, 5]}]\n",
    "ego_pos_past_edge": "ego: {route: [WC, CE], depart_pos_m: 5000}\n",
    "ego_lane_missing": "ego: {route: [WC, CE], depart_lane: '9'}\n",
    "ego_lane_word": "ego: {route: [WC, CE], depart_lane: leftmost}\n",
    "flow_lane_missing": ROUTE + "demand: {flows: [{from: SC, to: CE, vehs_per_hour: 100, depart_lane: '4'}]}\n",
    "name_escapes": ROUTE + "name: ../../escape\n",
    "name_backslash": ROUTE + "name: 'a\\\\b'\n",
    "name_dots": ROUTE + "name: '..'\n",
    "name_too_long": ROUTE + f"name: {'n' * 200}\n",
    "seed_negative": ROUTE + "seed: -1\n",
    "seed_beyond_sumo": ROUTE + "seed: 99999999999\n",
    "seed_float": ROUTE + "seed: 1.5\n",
    "not_utf8": ROUTE.encode() + b"description: caf\xe9 cr\xe8me\n",
    "suite_seed_negative": "scenarios: [highway]\nseeds: [0, -3]\n",
}


@dataclass(frozen=True)
class Case:
    """One bad input: ``run(ctx)`` raises ``expect`` (a type) or returns exit status ``expect``."""

    id: str
    run: Callable[[Ctx], Any]
    expect: type[BaseException] | int
    fragment: str


@dataclass
class Ctx:
    """What a row may use: the prepared files, a fresh --out path, the cache and monkeypatch."""

    files: Path
    out: Path
    cache: Path
    monkeypatch: pytest.MonkeyPatch

    def yaml(self, name: str) -> str:
        return str(self.files / f"{name}.yaml")


def render(ctx: Ctx, scenario: str) -> int:
    return render_main(["--scenario", scenario, "--steps", "1", "--out", str(ctx.out)])


def cli(name: str, fragment: str) -> Case:
    """A render CLI row on the prepared file ``name``: exit 2, one line holding ``fragment``."""
    return Case(f"render-{name}", lambda ctx: render(ctx, ctx.yaml(name)), 2, fragment)


def load(name: str, fragment: str, expect: type[BaseException] = ScenarioError) -> Case:
    """A library row: ``load_scenario`` (or ``suite_seeds``) of the prepared file ``name`` raises."""
    if name.startswith("suite_"):
        return Case(f"load-{name}", lambda ctx: suite_seeds(ctx.yaml(name)), expect, fragment)
    return Case(f"load-{name}", lambda ctx: load_scenario(ctx.yaml(name)), expect, fragment)


def with_cache(setup: Callable[[Path], Path]) -> Callable[[Ctx], int]:
    """Render the shipped ``highway`` with BEVCAR_CACHE_DIR at ``setup(tmp)``."""

    def run(ctx: Ctx) -> int:
        ctx.monkeypatch.setenv("BEVCAR_CACHE_DIR", str(setup(ctx.out.parent)))
        return render(ctx, "highway")

    return run


def _file(tmp: Path) -> Path:
    (tmp / "cache_file").write_text("a file, not a folder\n")
    return tmp / "cache_file"


def _dangling(tmp: Path) -> Path:
    (tmp / "cache_link").symlink_to(tmp / "nowhere")
    return tmp / "cache_link"


def _loop(tmp: Path) -> Path:
    (tmp / "loop_a").symlink_to(tmp / "loop_b")
    (tmp / "loop_b").symlink_to(tmp / "loop_a")
    return tmp / "loop_a"


def _under_file(tmp: Path) -> Path:
    return _file(tmp) / "sub"


def _long_name(tmp: Path) -> Path:
    return tmp / ("c" * 300)


def _not_writable(tmp: Path) -> Path:
    folder = tmp / "read_only"
    folder.mkdir()
    folder.chmod(0o555)
    return folder


def _not_writable_as_root(ctx: Ctx) -> int:
    """As root every folder is writable to os.access; the check itself is what is tested here."""
    folder = ctx.out.parent / "read_only_root"
    folder.mkdir()
    real_access = os.access
    ctx.monkeypatch.setattr(os, "access", lambda p, mode, **kw: Path(p) != folder and real_access(p, mode, **kw))
    ctx.monkeypatch.setenv("BEVCAR_CACHE_DIR", str(folder))
    return render(ctx, "highway")


def _link_out_of_cache(ctx: Ctx) -> Any:
    """A ``demand`` folder inside the cache that is a link to a folder outside it."""
    cache = ctx.out.parent / "linked_cache"
    outside = ctx.out.parent / "outside"
    cache.mkdir()
    outside.mkdir()
    (cache / "demand").symlink_to(outside)
    scn = load_scenario(ctx.yaml("good"))
    ctx.monkeypatch.setenv("BEVCAR_CACHE_DIR", str(cache))
    return write_demand(scn, scn.net_file(), 0, ("WC", "CE"))


def _env(**kwargs: Any) -> Callable[[Ctx], Any]:
    return lambda ctx: SumoDriveEnv("highway", **kwargs)


def _reset(**kwargs: Any) -> Callable[[Ctx], Any]:
    def run(ctx: Ctx) -> Any:
        env = SumoDriveEnv("highway", duration_s=1.0)
        try:
            return env.reset(**kwargs)
        finally:
            env.close()

    return run


def _good(ctx: Ctx) -> scenarios.Scenario:
    return load_scenario(ctx.yaml("good"), validate=False)


def _bypassed_infinite_duration(ctx: Ctx) -> Any:
    """The old endless loop: a Scenario whose duration slipped past every check (set behind the
    frozen dataclass's back) is still refused by the demand writer instead of looping forever."""
    scn = _good(ctx)
    object.__setattr__(scn, "duration_s", math.inf)
    return write_demand(scn, scn.net_file(), 0, ("WC", "CE"))


IS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0
SEED_RANGE = "must be in [0, 2147483647] (SUMO takes a 32-bit seed)"

CASES: list[Case] = [
    # --- scenario YAML through the render CLI (exit 2, one line) -------------------------------
    cli("duration_nan", "'duration_s' must be a finite number of seconds, got nan"),
    cli("duration_inf", "'duration_s' must be a finite number of seconds, got inf"),
    cli("duration_negative", "'duration_s' must be > 0 s, got -5"),
    cli("duration_zero", "'duration_s' must be > 0 s, got 0"),
    cli("duration_a_year", "'duration_s' must be <= 86400 s"),
    cli("duration_text", "'duration_s' must be a number of seconds, got 'ten'"),
    cli("step_nan", "'step_length_s' must be a finite number"),
    cli("step_longer_than_duration", "longer than duration_s 0.5"),
    cli("five_million_vehicles", "'demand.initial_vehicles' is 5000000; one episode holds at most 100000"),
    cli("period_too_short", "'demand.period_s' asks for about 3601000 vehicles"),
    cli("pedestrians_too_many", "'demand.pedestrian_period_s' asks for about 3600000"),
    cli("density_too_high", "'demand.initial_per_lane_km' must be <= 200"),
    cli("flow_too_dense", "'demand.flows[0].vehs_per_hour' must be <= 36000"),
    cli("event_after_end", "'events[0].at_s' 50 is not before the end of the scenario (duration_s 10)"),
    cli("event_range_past_end", "'events[0].at_s' 50 is not before the end"),
    cli("event_at_end", "'events[0].at_s' 10 is not before the end"),
    cli("event_time_nan", "'events[0].at_s' must be a finite number"),
    cli("event_gap_inf", "'events[0].gap_m' must be a finite number"),
    cli("duplicate_top_key", "key 'duration_s' appears twice in one mapping (lines 4 and 5)"),
    cli("duplicate_nested_key", "key 'period_s' appears twice"),
    cli("stopped_past_edge", "pos_m (stopped_vehicle at 1 s) 5000 m is past the end of edge 'WC', which is 293.3 m long"),
    cli("spawn_range_past_edge", "9999 m is past the end of edge 'WC'"),
    cli("stopped_lane_missing", "is lane 7, but edge 'WC' has 3 lane(s)"),
    cli("spawn_lane_range_missing", "is lane 5, but edge 'CE' has 3 lane(s)"),
    cli("ego_pos_past_edge", "ego.depart_pos_m 5000 m is past the end of edge 'WC'"),
    cli("ego_lane_missing", "ego.depart_lane is lane 9, but edge 'WC' has 3 lane(s)"),
    cli("ego_lane_word", "'ego.depart_lane' must be a lane index (0, 1, ...) or one of"),
    cli("flow_lane_missing", "demand.flows[0].depart_lane is lane 4, but edge 'SC' has 2 lane(s)"),
    cli("name_escapes", "scenario name '../../escape' holds '/', '..'"),
    cli("name_backslash", "holds '\\\\'"),
    cli("name_dots", "scenario name '..' holds '..'"),
    cli("name_too_long", "keep it to 128 bytes"),
    cli("seed_negative", f"'seed' {SEED_RANGE}, got -1"),
    cli("seed_beyond_sumo", f"'seed' {SEED_RANGE}, got 99999999999"),
    cli("seed_float", "'seed' must be an integer, got 1.5"),
    cli("not_utf8", "not UTF-8 text (byte 0xe9 on line 4); save the file as UTF-8"),
    Case("render-procedural-seed-beyond-sumo", lambda ctx: render(ctx, "procedural:grid:99999999999"), 2,
         "SEED an integer in [0, 2147483647]"),
    # --- the same checks through the library ----------------------------------------------------
    load("duration_inf", "must be a finite number of seconds"),
    load("five_million_vehicles", "at most 100000"),
    load("duplicate_top_key", "appears twice"),
    load("not_utf8", "not UTF-8 text"),
    load("suite_seed_negative", f"'seeds[1]' {SEED_RANGE}, got -3"),
    Case("code-with-infinite-duration", lambda ctx: _good(ctx).with_(duration_s=math.inf), ScenarioError,
         "duration_s' must be a finite number of seconds"),
    Case("code-with-negative-duration", lambda ctx: _good(ctx).with_(duration_s=-1.0), ScenarioError,
         "duration_s' must be > 0 s"),
    Case("code-with-escaping-name", lambda ctx: _good(ctx).with_(name="../x"), ScenarioError, "holds '/', '..'"),
    Case("code-with-seed-beyond-sumo", lambda ctx: _good(ctx).with_(seed=2**31), ScenarioError, SEED_RANGE),
    Case("demand-negative-episode-seed", lambda ctx: write_demand(_good(ctx), _good(ctx).net_file(), -1, ("WC",)),
         ScenarioError, f"'episode seed' {SEED_RANGE}"),
    Case("code-procedural-seed-negative", lambda ctx: procedural_scenario("grid", -2), ScenarioError, SEED_RANGE),
    Case("demand-endless-duration", _bypassed_infinite_duration, ScenarioError, "asks for about inf vehicles"),
    # --- cache folder problems (exit 2, one line naming the real problem) -----------------------
    Case("cache-is-a-file", with_cache(_file), 2, "(BEVCAR_CACHE_DIR) is a file, not a folder; set BEVCAR_CACHE_DIR"),
    Case("cache-dangling-link", with_cache(_dangling), 2, "is a dangling symbolic link (to "),
    Case("cache-symlink-loop", with_cache(_loop), 2, "is a symbolic link loop"),
    Case("cache-under-a-file", with_cache(_under_file), 2, "which is a file, not a folder"),
    Case("cache-name-too-long", with_cache(_long_name), 2, "has a name of 300 bytes, longer than the 255"),
    Case("cache-not-writable-root", _not_writable_as_root, 2, "is not writable; set BEVCAR_CACHE_DIR to a writable folder"),
    Case("cache-link-out-of-cache", _link_out_of_cache, UsageError, "outside the build cache folder"),
    # --- the gym environment ------------------------------------------------------------------------
    Case("env-duration-negative", _env(duration_s=-1.0), UsageError, "duration_s must be None"),
    Case("env-duration-zero", _env(duration_s=0), UsageError, "number of seconds in (0, 86400], got 0"),
    Case("env-duration-nan", _env(duration_s=math.nan), UsageError, "got nan"),
    Case("env-duration-inf", _env(duration_s=math.inf), UsageError, "got inf"),
    Case("env-duration-text", _env(duration_s="5"), UsageError, "got '5'"),
    Case("env-reset-unknown-option", _reset(options={"scenarioo": "highway"}), UsageError,
         "unknown key(s) ['scenarioo']; the valid keys are ['scenario']"),
    Case("env-reset-options-not-dict", _reset(options=["highway"]), UsageError, "must be a dict with keys ['scenario']"),
    Case("env-reset-scenario-not-str", _reset(options={"scenario": 3}), UsageError, "must be a scenario name or path"),
    Case("env-reset-seed-negative", _reset(seed=-1), UsageError, "integer >= 0, got -1"),
    Case("env-reset-seed-beyond-sumo", _reset(seed=2**31), UsageError, "must be <= 2147483647 for a SUMO scenario"),
]
if not IS_ROOT:
    CASES.append(Case("cache-not-writable", with_cache(_not_writable), 2, "is not writable"))


# --- the table ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("bad_scenarios")
    for name, body in YAMLS.items():
        text = body if name.startswith("suite_") else (BASE.encode() + body if isinstance(body, bytes) else BASE + body)
        (d / f"{name}.yaml").write_bytes(text if isinstance(text, bytes) else text.encode())
    (d / "good.yaml").write_text(BASE + ROUTE + "duration_s: 5\n")
    return d


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


def test_table_is_large_and_ids_are_unique() -> None:
    assert len(CASES) >= 30
    assert len({c.id for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(
    case: Case, files: Path, cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv("BEVCAR_CACHE_DIR", str(cache))
    out = tmp_path / "out"
    ctx = Ctx(files, out, cache, monkeypatch)
    if isinstance(case.expect, int):
        code = case.run(ctx)
        captured = capsys.readouterr()
        lines = [line for line in captured.err.splitlines() if line.strip()]
        assert code == case.expect, f"exit {code}, stderr:\n{captured.err}"
        assert len(lines) == 1 and lines[0].startswith("python -m sim.tools.render: error: "), captured.err
        assert case.fragment in lines[0], lines[0]
        assert captured.out == ""
        assert not out.exists(), f"{out} was created although the input was refused"
    else:
        with pytest.raises(case.expect) as info:
            case.run(ctx)
        message = str(info.value)
        assert case.fragment in message, message
        assert "\n" not in message, message


def test_valid_scenarios_still_load(files: Path, cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The limits leave valid files alone: the good file and every shipped scenario and suite."""
    monkeypatch.setenv("BEVCAR_CACHE_DIR", str(cache))
    scn = load_scenario(files / "good.yaml")
    assert scn.duration_s == 5.0 and scn.seed == 0
    assert scn.with_(duration_s=2.0, seed=2**31 - 1).seed == 2**31 - 1
    for name in scenarios.list_scenarios():
        load_scenario(name, validate=False)
    for suite in scenarios.list_suites():
        scenarios.load_suite(suite)
        suite_seeds(suite)
    path = write_demand(scn, scn.net_file(), 3, ("WC", "CE"))
    assert cache_dir() in path.parents and path.is_file()


def test_a_bad_scenario_is_one_stderr_line_from_the_command_line(files: Path, cache: Path, tmp_path: Path) -> None:
    """The real ``python -m sim.tools.render`` process: exit 2 and one line on stderr."""
    env = {**os.environ, "BEVCAR_CACHE_DIR": str(cache), "OMP_NUM_THREADS": "1"}
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "sim.tools.render", "--scenario", str(files / "duration_inf.yaml"), "--steps", "1", "--out", str(out)],
        capture_output=True, text=True, env=env, timeout=300, check=False,
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "'duration_s' must be a finite number" in proc.stderr, proc.stderr
    assert not out.exists()


# --- the environment over a short episode ---------------------------------------------------------


def test_step_after_the_episode_ended_asks_for_reset() -> None:
    """Following gymnasium's rules: once terminated or truncated, step() raises ResetNeeded
    (here also a UsageError, one line) until reset() starts the next episode."""
    env = SumoDriveEnv("highway", duration_s=0.3)
    try:
        env.reset(seed=0)
        done, steps = False, 0
        while not done:
            _, _, terminated, truncated, info = env.step(np.zeros(2, np.float32))
            done, steps = terminated or truncated, steps + 1
            assert steps < 10
        assert info["end_reason"] == "duration"
        for _ in range(2):  # every further step, not only the first, is refused
            with pytest.raises(EpisodeEndedError, match=r"episode ended \(duration\); call reset\(\)") as err:
                env.step(np.zeros(2, np.float32))
        assert isinstance(err.value, gym.error.ResetNeeded) and isinstance(err.value, UsageError)
        env.reset(seed=1)
        env.step(np.zeros(2, np.float32))  # a new episode steps again
    finally:
        env.close()


def test_check_env_and_a_gym_make_episode_raise_no_warning() -> None:
    """gymnasium's checker accepts the env, and PassiveEnvChecker (gym.make) stays silent on a
    normal episode with warnings turned into errors."""
    env = gym.make(f"sim.closedloop.env:{ENV_ID}", scenario="highway", duration_s=1.0)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env = gym.make(f"sim.closedloop.env:{ENV_ID}", scenario="highway", duration_s=0.5)
        try:
            env.reset(seed=0)
            done, steps = False, 0
            while not done:
                _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                done, steps = terminated or truncated, steps + 1
            assert steps <= 6
            with pytest.raises(gym.error.ResetNeeded, match=r"call reset\(\)"):
                env.step(env.action_space.sample())
            env.reset(seed=1, options={"scenario": "highway"})
        finally:
            env.close()
