"""One corruption path: the closed loop corrupts its frame stream exactly as the open-loop sweep does.

The environment passes every rendered frame through a :class:`CorruptionStream` before perception;
feeding the same clean frames through a fresh stream (what ``bevcar.robustness`` does per run)
must give the same corrupted frames. At 10 Hz the temporal corruptions get their full history.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from bevcontract import CAMERA_NAMES, SensorFrame
from corruptions import get_corruption
from corruptions.camera_failures import FROZEN_LAG_S
from corruptions.stream import CorruptionStream
from sim.closedloop.env import SumoDriveEnv
from sim.closedloop.perception import FunctionProvider

STEPS = 12  # 1.2 s at 10 Hz: longer than the longest lag (1.0 s at severity 5)
SEED = 7
CASES = [("frame_lost_hold", 5), ("camera_latency", 5), ("frozen_frame", 5)]


def _closed_loop(name: str, severity: int) -> tuple[list[SensorFrame], list[SensorFrame]]:
    """(clean frames the env rendered, frames that reached perception), in time order."""
    perceived: list[SensorFrame] = []

    def record(world: Any, target: Any, frame: SensorFrame | None) -> np.ndarray:
        assert frame is not None
        perceived.append(frame)
        return target.stack().astype(np.float32)

    provider = FunctionProvider(record, "recording")
    provider.needs_sensors = True
    stream = CorruptionStream(get_corruption(name), severity, seed=SEED)
    env = SumoDriveEnv("highway-env:highway", perception=provider, corruption=stream, duration_s=3.0)
    clean: list[SensorFrame] = []
    try:
        env.reset(seed=0)
        clean.append(env.frame)
        for _ in range(STEPS):
            env.step(env.action_from(0.0, 0.0))
            clean.append(env.frame)
    finally:
        env.close()
    return clean, perceived


@pytest.fixture(scope="module", params=CASES, ids=[f"{n}@{s}" for n, s in CASES])
def run(request: pytest.FixtureRequest) -> tuple[str, int, list[SensorFrame], list[SensorFrame]]:
    name, severity = request.param
    clean, perceived = _closed_loop(name, severity)
    return name, severity, clean, perceived


def test_closed_loop_corrupts_like_the_open_loop(run: tuple[str, int, list[SensorFrame], list[SensorFrame]]) -> None:
    name, severity, clean, perceived = run
    assert len(clean) == len(perceived) == STEPS + 1
    open_loop = CorruptionStream(get_corruption(name), severity, seed=SEED)
    expected = [open_loop(f) for f in clean]
    for got, want in zip(perceived, expected, strict=True):
        assert got.frame_id == want.frame_id
        np.testing.assert_array_equal(got.images, want.images)
        np.testing.assert_array_equal(got.radar.points, want.radar.points)
        assert got.meta["corruptions"] == want.meta["corruptions"]


def _log(frame: SensorFrame, name: str) -> dict[str, Any]:
    entries = [e for e in frame.meta["corruptions"] if e["name"] == name]
    assert len(entries) == 1, frame.meta["corruptions"]
    return entries[0]


def test_temporal_corruptions_get_their_full_history_at_10_hz(run: tuple[str, int, list[SensorFrame], list[SensorFrame]]) -> None:
    name, severity, clean, perceived = run
    if name == "frame_lost_hold":
        # lost cameras show the previous frame, not the oldest one kept
        held = 0
        for i in range(1, len(clean)):
            log = _log(perceived[i], name)
            assert log["source_frame"] == clean[i - 1].frame_id
            for k in (CAMERA_NAMES.index(c) for c in log["cameras"]):
                np.testing.assert_array_equal(perceived[i].images[k], clean[i - 1].images[k])
            held += len(log["cameras"])
        assert held > 0, "severity 5 loses some camera within the run"
        return
    lag_s = FROZEN_LAG_S[severity - 1]
    assert lag_s >= 0.5
    last = _log(perceived[-1], name)
    assert last["lag_s"] == pytest.approx(lag_s, abs=1e-6), "the full lag, not capped by a short history"
    assert last["source_frame"] == clean[-1 - round(lag_s * 10)].frame_id
    lags = [_log(f, name).get("lag_s", 0.0) for f in perceived]
    assert max(lags) >= 0.5


def test_reset_restarts_the_stream_and_clean_runs_are_untouched() -> None:
    stream = CorruptionStream(get_corruption("camera_latency"), 5, seed=SEED)
    provider = FunctionProvider(lambda w, t, f: t.stack().astype(np.float32), "recording")
    provider.needs_sensors = True
    env = SumoDriveEnv("highway-env:highway", perception=provider, corruption=stream, duration_s=2.0)
    try:
        env.reset(seed=0)
        env.step(env.action_from(0.0, 0.0))
        assert len(stream.history) == 2
        env.reset(seed=1)
        assert [f.frame_id for f in stream.history] == [env.frame.frame_id]
        assert _log(env.perceived_frame, "camera_latency")["fallback"] == "no history"
    finally:
        env.close()


def test_corruption_needs_rendered_frames() -> None:
    stream = CorruptionStream(get_corruption("camera_latency"), 3)
    with pytest.raises(ValueError, match="rendered sensor frames"):
        SumoDriveEnv("highway-env:highway", perception="surrogate", corruption=stream)
    with pytest.raises(ValueError, match="CorruptionStream"):
        SumoDriveEnv("highway-env:highway", perception="oracle", observation="sensors", corruption="camera_latency")
