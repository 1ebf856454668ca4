"""The surrogate perception error model: contract, determinism, the fit as code, profiles, bad input."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import numpy as np
import pytest

from bevcontract import MAP_CLASSES, BEVTarget, records
from bevcontract.errors import ConfigError
from metrics.iou import IoUAccumulator
from sim.closedloop.perception import SurrogateProvider, make_provider
from sim.closedloop.surrogate import FIXED_ASSUMPTIONS, SurrogatePEM, all_profiles, known_profiles, load_params
from sim.closedloop.surrogate.cli import fixed_fingerprint, main
from sim.closedloop.surrogate.fit import MIN_FIT_FRAMES, FrameSet, evaluate, fingerprint, gt_frames

DATA = Path(__file__).parent / "data"
SMALL_FIT = DATA / "surrogate_fit_small.json"
#: A small frame set of one scenario (shared by the record-fit tests; cached per session).
SMALL_FS = FrameSet(("highway",), seed=2000, episodes=1, frames_per_episode=8)


@pytest.fixture(scope="module")
def small_frames() -> list[BEVTarget]:
    return gt_frames(SMALL_FS)


def _synthetic(n: int = 4, seed: int = 0) -> list[BEVTarget]:
    """Synthetic GT: a road band, dividers, and car blobs at all ranges."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        m = np.zeros((7, 200, 200), np.uint8)
        m[0, :, 85:115] = 1
        m[6, :, 99:101] = 1
        m[2, 140:148, 85:115] = 1
        v = np.zeros((200, 200), np.uint8)
        for _ in range(12):
            r, c = int(rng.integers(5, 190)), int(rng.integers(86, 110))
            v[r : r + 9, c : c + 4] = 1
        out.append(BEVTarget(vehicle=v, map=m, valid=np.ones((200, 200), np.uint8)))
    return out


# --- the model -------------------------------------------------------------------------------------


def test_output_contract_and_determinism() -> None:
    t = _synthetic(1)[0]
    a, b = SurrogatePEM(load_params()), SurrogatePEM(load_params())
    a.reset(np.random.default_rng(7))
    b.reset(np.random.default_rng(7))
    pa, pb = a.apply(t), b.apply(t)
    assert pa.dtype == np.float32 and pa.shape == (8, 200, 200)
    assert 0.0 <= pa.min() and pa.max() <= 1.0
    np.testing.assert_array_equal(pa, pb)
    assert not np.shares_memory(pa, a.apply(t))


def test_vehicle_parameters_never_move_the_map_draws() -> None:
    """The fit bisects vehicle and map parameters together: their random streams must not mix."""
    t = _synthetic(1)[0]
    base = load_params("paper:bevcar", "day")
    outs = []
    for miss in ([0.0, 0.0, 0.0], [0.9, 0.9, 0.9]):
        pem = SurrogatePEM({**base, "miss": miss, "fp_rate": 3.0})
        pem.reset(np.random.default_rng(1))
        outs.append(pem.apply(t))
    np.testing.assert_array_equal(outs[0][:7], outs[1][:7])
    assert outs[0][7].sum() > outs[1][7].sum()


def test_error_ordering_camera_only_worse_and_night_map_worse(small_frames: list[BEVTarget]) -> None:
    def iou(profile: str, cond: str) -> dict[str, float]:
        return evaluate(load_params(profile, cond), small_frames, seed=5, repeats=2)

    fus, cam = iou("paper:bevcar", "day"), iou("paper:camera-only", "day")
    assert cam["vehicle_35-50m"] < fus["vehicle_35-50m"]
    assert fus["vehicle_0-20m"] > fus["vehicle_35-50m"]
    assert iou("paper:bevcar", "night")["map"] < fus["map"]
    assert iou("paper:camera-only", "night")["vehicle"] < cam["vehicle"]


def test_evaluation_is_the_official_dataset_iou() -> None:
    ts = _synthetic(3)
    params = load_params("paper:bevcar", "rain")
    got = evaluate(params, ts, seed=3, repeats=1)
    pem = SurrogatePEM(params)
    pem.reset(np.random.default_rng([3, 0]))
    acc = IoUAccumulator()
    for t in ts:
        acc.update(pem.apply(t), t, "day")
    res = acc.result()
    assert got["vehicle"] == pytest.approx(res["vehicle_iou"])
    assert got["vehicle_35-50m"] == pytest.approx(res["vehicle_iou_rings"]["35-50m"])
    assert got["map"] == pytest.approx(res["map_miou_official"])


# --- the fit is code that reproduces its output ---------------------------------------------------


def test_small_refit_reproduces_the_stored_fit_exactly(tmp_path: Path) -> None:
    """The stored file records its own command; running it again must give the same numbers."""
    stored = json.loads(SMALL_FIT.read_text())["profiles"]
    commands = {p["fit"]["command"] for p in stored.values()}
    assert len(commands) == 1
    cmd = shlex.split(commands.pop())
    assert cmd[:4] == ["python", "-m", "sim.closedloop.surrogate", "fit"]
    out = tmp_path / "refit.json"
    assert main([*cmd[3:], "--out", str(out)]) == 0
    fresh = json.loads(out.read_text())["profiles"]
    for name, prof in stored.items():
        got = fresh[name]
        assert got["fit"]["fit_frames"]["fingerprint"] == prof["fit"]["fit_frames"]["fingerprint"], (
            f"the fit frames changed (scenario edited?); regenerate {SMALL_FIT} with: "
            f"{' '.join(cmd)} --out {SMALL_FIT.relative_to(Path.cwd()) if SMALL_FIT.is_relative_to(Path.cwd()) else SMALL_FIT}"
        )
        assert got == prof


def test_shipped_profiles_record_their_fit_and_its_frames_regenerate() -> None:
    """Every shipped profile says how it was made; its fit frames are what the code makes today."""
    profs = all_profiles()
    assert {"paper:bevcar", "paper:camera-only", "measured:tiny:clean", "measured:tiny:night@3"} <= set(profs)
    seen: dict[str, str] = {}
    for name, p in profs.items():
        fit = p["fit"]
        assert fit["command"].startswith("python -m sim.closedloop.surrogate fit "), name
        assert fit["fixed_assumptions"] == fixed_fingerprint(), f"{name} was fitted under other fixed assumptions: refit"
        meta = fit["fit_frames"]
        assert meta["n_frames"] >= MIN_FIT_FRAMES
        assert fit["validation_frames"] and not set(fit["validation_frames"]["scenarios"]) & set(meta["scenarios"])
        key = json.dumps([meta[k] for k in ("scenarios", "seed", "episodes", "frames_per_episode", "stride", "warmup_steps")])
        if key not in seen:
            fs = FrameSet(tuple(meta["scenarios"]), meta["seed"], meta["episodes"], meta["frames_per_episode"], meta["stride"], meta["warmup_steps"])
            ts = gt_frames(fs)
            assert len(ts) == meta["n_frames"]
            seen[key] = fingerprint(ts)
        assert seen[key] == meta["fingerprint"], f"{name}: fit frames changed since the fit; rerun {fit['command']}"
        cells = {r["cell"] for r in p["report"]}
        assert {"vehicle 0-20m", "vehicle 20-35m", "vehicle 35-50m"} <= cells
        if p["kind"] == "measured":
            assert fit["source"]["frames"] >= MIN_FIT_FRAMES


def test_measured_profiles_were_fitted_on_the_weights_that_ship() -> None:
    """A measured profile stands in for the shipped network in the closed loop: new weights in
    bevcar/weights without a refit would leave the surrogate imitating a model that is gone."""
    from bevcar.network.checkpoint import shipped_weights
    from bevcar.provenance import sha256_file

    measured = {n: p for n, p in all_profiles().items() if p["kind"] == "measured"}
    assert measured
    for name, p in measured.items():
        src = p["fit"]["source"]
        path = shipped_weights(src["model"])
        assert path is not None, name
        assert src["weights"]["sha256"] == sha256_file(path), (
            f"{name} was fitted on other {src['model']} weights than bevcar/weights ships; refit: {p['fit']['command']}"
        )


def _write_records(
    run_dir: Path, params: dict, frames: list[BEVTarget], model: str, run: str, draws: int = 1, drop: tuple[str, ...] = ()
) -> None:
    """Robustness-job records (per-frame raw IoU counts) of a 'network' that is a known PEM,
    ``draws`` independent passes over ``frames`` (more passes: less noise in the targets);
    ``drop``: count keys removed from every group (records of an older job version)."""
    recs = []
    for d in range(draws):
        pem = SurrogatePEM(params)
        pem.reset(np.random.default_rng(99 + d))
        for i, t in enumerate(frames):
            acc = IoUAccumulator()
            acc.update(pem.apply(t), t, "day", scene="s")
            sums = acc.sums()
            for group in [*(sums[g] for g in ("all", "day", "rain", "night")), *sums["scenes"].values()]:
                for key in drop:
                    group.pop(key, None)
            k = d * len(frames) + i
            recs.append({"model": model, "run": run, "frame_index": k, "frame_id": f"f{k}", "condition": "day", "scene": "s", "sums": sums})
    records.append(run_dir / "records.jsonl", recs)


_FIT_ARGS = ["--scenarios", "highway", "--seed", "2000", "--episodes", "1", "--frames-per-episode", "8",
             "--validate-scenarios", "none", "--repeats", "4", "--iters", "8"]  # fmt: skip


def test_fit_from_older_records_fits_the_false_positive_rate(tmp_path: Path, small_frames: list[BEVTarget]) -> None:
    """Records without phantom counts (an older job) still fit one uniform false-positive rate."""
    truth = {"miss": [0.05, 0.35, 0.75], "reach_m": {c: 22.0 for c in MAP_CLASSES}, "fp_rate": 3.0}
    _write_records(tmp_path, truth, small_frames, "toy", "clean", draws=4, drop=("vehicle_phantoms",))
    assert main(["fit", "--from", str(tmp_path), *_FIT_ARGS]) == 0
    prof = all_profiles(tmp_path / "surrogate_profiles.json")["measured:toy:clean"]
    assert "phantoms" not in prof["params"]
    assert "vehicle_fp_cells" in prof["fitted_cells"] and abs(prof["params"]["fp_rate"] - 3.0) < 1.0
    fp_row = next(r for r in prof["report"] if r["cell"] == "vehicle FP cells / frame")
    assert abs(fp_row["fit"] - fp_row["target"]) < 0.1 * fp_row["target"]


def test_fit_from_records_recovers_a_known_model_and_the_loop_loads_it(
    tmp_path: Path, small_frames: list[BEVTarget], capsys: pytest.CaptureFixture[str]
) -> None:
    phantoms = {"per_frame_rings": [0.5, 1.0, 2.0], "on_drivable_rings": [1.0, 0.8, 0.5], "blob_cells": 24.0}
    truth = {"miss": [0.05, 0.35, 0.75], "reach_m": {c: 22.0 for c in MAP_CLASSES}, "phantoms": phantoms, "grow_cells": 1.4,
             "cover": [0.9, 0.7, 0.5]}  # fmt: skip
    truth["reach_m"]["drivable_area"] = 40.0
    _write_records(tmp_path, truth, small_frames, "toy", "clean", draws=4)
    assert main(["fit", "--from", str(tmp_path), *_FIT_ARGS]) == 0
    file = tmp_path / "surrogate_profiles.json"
    prof = all_profiles(file)["measured:toy:clean"]
    miss = prof["params"]["miss"]
    assert miss[0] < miss[1] < miss[2]
    assert abs(miss[2] - 0.75) < 0.2 and abs(miss[0] - 0.05) < 0.2
    assert abs(prof["params"]["reach_m"]["drivable_area"] - 40.0) < 5.0
    # the records count phantom objects, so their rate per ring and their size are fitted
    got = prof["params"]["phantoms"]
    assert "phantoms_0-20m" in prof["fitted_cells"] and "fp_rate" not in prof["params"]
    assert np.allclose(got["per_frame_rings"], phantoms["per_frame_rings"], atol=0.4)  # targets: 128 noisy frames
    assert np.allclose(got["on_drivable_rings"], phantoms["on_drivable_rings"], atol=0.25)
    assert abs(got["blob_cells"] - 24.0) < 6.0
    # the false-positive cells that are not phantoms fit the growth of the kept blobs
    assert abs(prof["params"]["grow_cells"] - 1.4) < 0.4
    # the records count the cars found, so the misses are the cars not found and the cover the
    # share of a found car's cells the 'network' marks
    assert np.allclose(miss, truth["miss"], atol=0.2), miss  # 8 frames: 2-11 distinct cars per ring
    assert np.allclose(prof["params"]["cover"], truth["cover"], atol=0.1), prof["params"]["cover"]
    rows = {r["cell"]: r for r in prof["report"]}
    fp_row = rows["vehicle FP cells / frame"]
    assert fp_row["fit_goal"] == fp_row["target"] and abs(fp_row["fit"] - fp_row["target"]) < 0.1 * fp_row["target"]
    # the misses are fitted to the recall per ring; precision and the ring IoUs follow from the
    # rest: independent checks
    for r in ("0-20m", "20-35m", "35-50m"):
        rec = rows[f"vehicle recall {r}"]
        assert rec["fit_goal"] == rec["target"] and abs(rec["fit"] - rec["target"]) < 3.0, rec
        found = rows[f"vehicle object recall {r}"]
        assert found["fit_goal"] == found["target"] and abs(found["fit"] - found["target"]) < 4.0, found
        iou = rows[f"vehicle {r}"]
        assert iou["fit_goal"] is None and abs(iou["fit"] - iou["target"]) < 4.0, iou
    assert rows["vehicle precision"]["fit_goal"] is None
    assert abs(rows["vehicle precision"]["fit"] - rows["vehicle precision"]["target"]) < 5.0
    capsys.readouterr()
    assert main(["validate", "--profiles", str(file), "--profile", "measured:toy:clean"]) == 0
    out = capsys.readouterr().out
    assert "changed since the fit" not in out  # the same frames regenerate
    fit_col = {r["cell"]: r["fit"] for r in prof["report"]}
    assert f"| vehicle 35-50m | any | {prof['report'][2]['target']:.1f} | " in out and f"{fit_col['vehicle 35-50m']:.1f} |" in out
    prov = make_provider("surrogate", profile="measured:toy:clean", profiles=str(file))
    assert isinstance(prov, SurrogateProvider) and not prov.needs_sensors
    with pytest.raises(ConfigError, match="measured:toy:clean"):
        make_provider("surrogate", profile="measured:toy:night@3", profiles=str(file))


def test_records_without_object_counts_fit_misses_to_cell_recall(tmp_path: Path, small_frames: list[BEVTarget]) -> None:
    """Older records (phantoms but no true-object counts) keep the earlier fit: no cover, and the
    misses take the whole recall, so partly marked cars read as cars not found: the same draws
    with the object counts fit lower misses in every ring."""
    phantoms = {"per_frame_rings": [0.5, 1.0, 2.0], "on_drivable_rings": [1.0, 0.8, 0.5], "blob_cells": 24.0}
    truth = {"miss": [0.05, 0.35, 0.75], "reach_m": {c: 22.0 for c in MAP_CLASSES}, "phantoms": phantoms, "grow_cells": 1.4,
             "cover": [0.6, 0.5, 0.4]}  # fmt: skip
    miss = {}
    for label, drop in (("old", ("vehicle_objects",)), ("new", ())):
        run = tmp_path / label
        run.mkdir()
        _write_records(run, truth, small_frames, "toy", "clean", draws=2, drop=drop)
        assert main(["fit", "--from", str(run), *_FIT_ARGS]) == 0
        prof = all_profiles(run / "surrogate_profiles.json")["measured:toy:clean"]
        assert ("cover" in prof["params"]) == (label == "new")
        assert ("vehicle_object_recall_0-20m" in prof["fitted_cells"]) == (label == "new")
        miss[label] = np.asarray(prof["params"]["miss"])
    assert np.all(miss["old"] > miss["new"] + 0.05), miss


def test_fit_jobs_run_profiles_in_parallel_with_the_same_result(tmp_path: Path, small_frames: list[BEVTarget]) -> None:
    truth = {"miss": [0.1, 0.4, 0.7], "reach_m": {c: 22.0 for c in MAP_CLASSES}}
    _write_records(tmp_path, truth, small_frames, "toy", "clean", drop=("vehicle_phantoms", "vehicle_predicted", "vehicle_objects"))
    _write_records(tmp_path, {**truth, "miss": [0.3, 0.6, 0.9]}, small_frames, "toy", "night@3",
                   drop=("vehicle_phantoms", "vehicle_predicted", "vehicle_objects"))  # fmt: skip
    args = ["fit", "--from", str(tmp_path), *_FIT_ARGS, "--iters", "4"]
    assert main([*args, "--out", str(tmp_path / "one.json")]) == 0
    assert main([*args, "--jobs", "2", "--out", str(tmp_path / "two.json")]) == 0
    one, two = all_profiles(tmp_path / "one.json"), all_profiles(tmp_path / "two.json")
    names = ("measured:toy:clean", "measured:toy:night@3")
    assert all(one[n]["params"] == two[n]["params"] and one[n]["report"] == two[n]["report"] for n in names)
    assert one[names[0]]["params"]["miss"][2] < one[names[1]]["params"]["miss"][2]
    assert "--jobs" not in one[names[0]]["fit"]["command"]  # the result does not depend on it


def test_list_shows_every_profile_and_every_fixed_assumption(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in known_profiles():
        assert f"| {name} |" in out
    for key in FIXED_ASSUMPTIONS:
        assert f"- {key} = " in out
    assert "stale" not in out


# --- bad input: one line, exit 2 ------------------------------------------------------------------


def _few_records(d: Path) -> Path:
    _write_records(d, load_params(), _synthetic(3), "toy", "clean")
    return d


@pytest.mark.parametrize(
    ("case", "argv", "needle"),
    [
        ("unknown-profile", lambda d: ["validate", "--profile", "lidar"], "paper:camera-only"),
        ("no-records", lambda d: ["fit", "--from", str(d)], "no records"),
        ("not-a-folder", lambda d: ["fit", "--from", str(d / "nope")], "not a folder"),
        ("too-few-record-frames", lambda d: ["fit", "--from", str(_few_records(d))], f"at least {MIN_FIT_FRAMES}"),
        ("too-few-fit-frames", lambda d: ["fit", "--scenarios", "highway", "--episodes", "1", "--frames-per-episode", "2"], f"at least {MIN_FIT_FRAMES}"),
        ("unknown-paper-profile", lambda d: ["fit", "--paper", "paper:lidar"], "paper:bevcar"),
        ("name-without-from", lambda d: ["fit", "--name", "x"], "--from"),
        ("validate-overlaps-fit", lambda d: ["fit", "--scenarios", "highway", "--validate-scenarios", "highway", "--out", str(d / "p.json")], "never sees"),
        ("no-command", lambda d: [], "fit, list or validate"),
        ("bad-profile-file", lambda d: ["list", "--profiles", str(d / "missing.json")], "not found"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(case: str, argv, needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv(tmp_path)) == 2, case
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "error:" in err and needle in err, err


def test_unknown_profile_or_condition_through_the_provider() -> None:
    with pytest.raises(ConfigError, match="paper:camera-only"):
        make_provider("surrogate", profile="lidar")
    with pytest.raises(ConfigError, match="condition"):
        load_params("paper:bevcar", "snow")
    assert load_params("bevcar", "night") == load_params("paper:bevcar", "night")


def test_phantom_draws_grow_with_their_rate_and_keep_to_their_ring_and_road(small_frames: list[BEVTarget]) -> None:
    """Common random numbers: at a higher rate every frame holds at least the blobs it held
    (same places), and the blobs sit in their ring, on the road at share 1, off it at share 0."""
    from sim.closedloop.surrogate.model import _grid_geometry

    ring, _ = _grid_geometry()
    no_vehicle = {"miss": [1.0, 1.0, 1.0], "reach_m": {c: 0.0 for c in MAP_CLASSES}}

    def draws(rates: list[float], share: list[float]) -> list[np.ndarray]:
        pem = SurrogatePEM({**no_vehicle, "phantoms": {"per_frame_rings": rates, "on_drivable_rings": share, "blob_cells": 4.0}})
        pem.reset(np.random.default_rng(5))
        return [pem.apply(t)[7] > 0.5 for t in small_frames]

    low, high = draws([0.0, 1.0, 0.0], [1.0] * 3), draws([0.0, 3.0, 0.0], [1.0] * 3)
    assert sum(int(m.sum()) for m in low) > 0
    for lo, hi in zip(low, high, strict=True):
        assert not (lo & ~hi).any()  # every low-rate blob is still there
    cells = np.concatenate([ring[hi] for hi in high])
    assert (cells == 1).mean() > 0.85  # small blobs centred in 20-35 m (a few spill over its edge)
    on_road = np.concatenate([t.map[0][hi] > 0 for hi, t in zip(high, small_frames, strict=True)])
    assert on_road.mean() > 0.8  # share 1: on the drivable area
    off = draws([0.0, 3.0, 0.0], [0.0] * 3)
    assert np.mean([(t.map[0][m] > 0).mean() for m, t in zip(off, small_frames, strict=True) if m.any()]) < 0.2
