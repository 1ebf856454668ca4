"""Worker mode: a model served from another interpreter gives what it gives in process, and every
way a worker can fail ends in one ModelError line, without a process left behind."""

from __future__ import annotations

import gc
import importlib.util
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bevcontract.model import PROTOCOL_VERSION, ModelError
from bevcar.models import worker_server as wire
from bevcar.models.spec import resolve_factory
from bevcar.models.worker import WorkerModel
from sim.frame_source import SimStreamSpec, sim_frames

ROOT = Path(__file__).resolve().parents[1]

#: The model the tests serve: a deterministic function of the images, the radar points (through
#: the frame's ego_T_ref) and the reset seed, numpy only; ``mode`` picks a failure.
MODEL = '''
import os
import sys
import time

import numpy as np


class Probe:
    channels = ("drivable_area", "vehicle")

    def __init__(self, mode="ok", name="probe"):
        self.name, self.mode, self.calls, self.seed = name, mode, 0, 0
        self.needs = {"cameras": True, "radar": True, "image_hw": [112, 224], "history": 0, "device": "cpu"}

    def reset(self, seed):
        self.seed = int(seed or 0)

    def provenance(self):
        return {"prefix": sys.prefix, "torch_loaded": "torch" in sys.modules}

    def predict(self, frames):
        self.calls += 1
        if self.mode == "raise":
            raise ValueError("cannot read frame " + frames[0].frame_id)
        if self.mode == "exit" and self.calls == 2:
            os._exit(3)
        if self.mode == "hang" and self.calls == 2:
            time.sleep(120)
        print("predict", self.calls, "on", type(frames[0]).__name__)  # must not reach the channel,
        os.write(1, b"nor a write to file descriptor 1\\n")  # nor this
        out = np.zeros((len(frames), 2, 200, 200), np.float32)
        for i, f in enumerate(frames):
            h, w = f.image_hw
            img = f.images.astype(np.float64).mean(axis=(0, 3)) / 255.0
            out[i, 0] = np.resize(img, (200, 200)) * (0.5 + 0.5 * (h * w % 7) / 7)
            xyz = f.radar.points[:, :3].astype(np.float64) - f.ego_T_ref()[:3, 3]
            weight = 1.0 + f.radar.points[:, 5] + f.radar.sensor + 2.0 * f.radar.sweep
            hist, _, _ = np.histogram2d(xyz[:, 0], xyz[:, 1], bins=200, range=[[-50, 50], [-50, 50]], weights=weight)
            out[i, 1] = np.abs(hist) / (1.0 + np.abs(hist).max()) * (1.0 - 0.01 * self.seed)
            out[i, 1, 0, 0] = (f.timestamp_us % 1000) / 1000.0 * (f.condition == "day")
        return out


def build(mode="ok", name="probe"):
    return Probe(mode, name)
'''


def _load_make_env():
    spec = importlib.util.spec_from_file_location("worker_env_make_env", ROOT / "examples/worker_env/make_env.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def frames():
    return [f for f, _ in sim_frames(SimStreamSpec(scenarios=("urban_grid",), frames=3, seed=0))]


@pytest.fixture(scope="module")
def model_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("models") / "probe_model.py"
    path.write_text(MODEL)
    return path


@pytest.fixture(scope="module")
def other_env(tmp_path_factory) -> Path:
    """A new environment with numpy linked in, and nothing else of this one."""
    return _load_make_env().make_env(tmp_path_factory.mktemp("envs") / "env")


@pytest.fixture(autouse=True)
def _no_pythonpath(monkeypatch):
    # A PYTHONPATH that points at this checkout would make the testbed importable "over there".
    monkeypatch.delenv("PYTHONPATH", raising=False)


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_other_environment_gives_the_in_process_output(other_env, model_file, frames, tmp_path):
    for module in ("torch", "bevcar"):
        probe = subprocess.run([str(other_env), "-c", f"import {module}"], cwd=tmp_path, capture_output=True, text=True)
        assert probe.returncode != 0 and "ModuleNotFoundError" in probe.stderr, f"{module} importable in the new env"
    spec = f"{model_file}:build"
    factory, _ = resolve_factory(spec)
    local = factory()
    log = tmp_path / "worker.log"
    with WorkerModel(str(other_env), spec, {"name": "probe-w"}, log_path=log) as w:
        assert (w.name, w.channels) == ("probe-w", local.channels)
        assert w.needs.image_hw == (112, 224) and w.needs.radar and w.needs.device == "cpu"
        prov = w.provenance()
        assert prov["worker"]["python"] == str(other_env)
        assert prov["worker"]["frame_class"] == "worker_server.Frame"  # not the testbed's SensorFrame
        assert prov["prefix"] == str(other_env.parent.parent) and prov["torch_loaded"] is False
        np.testing.assert_array_equal(w.predict(frames[:2]), local.predict(frames[:2]))
        np.testing.assert_array_equal(w.predict(frames[2:]), local.predict(frames[2:]))
        w.reset(7)
        local.reset(7)
        out = w.predict(frames)
        assert out.dtype == np.float32 and out.shape == (3, 2, 200, 200)
        np.testing.assert_array_equal(out, local.predict(frames))
        pid = w.pid
    assert pid is not None and _gone(pid)
    text = log.read_text()
    assert "predict 3 on Frame" in text and "nor a write to file descriptor 1" in text  # prints went to the log


def test_missing_interpreter_and_interpreter_without_numpy(model_file, tmp_path):
    with pytest.raises(ModelError, match="'/no/such/env/bin/python' does not exist") as err:
        WorkerModel("/no/such/env/bin/python", f"{model_file}:build", {})
    assert "\n" not in str(err.value)
    bare = _load_make_env().make_env(tmp_path / "bare", numpy=False)
    with pytest.raises(ModelError, match="cannot import numpy") as err:
        WorkerModel(str(bare), f"{model_file}:build", {})
    assert str(bare) in str(err.value) and "\n" not in str(err.value)


def test_factory_that_raises_on_import(tmp_path):
    broken = tmp_path / "broken_model.py"
    broken.write_text("import numpy\n\nraise RuntimeError('no CUDA on this machine')\n\ndef build():\n    pass\n")
    log = tmp_path / "w.log"
    with pytest.raises(ModelError) as err:
        WorkerModel(sys.executable, f"{broken}:build", {}, log_path=log)
    msg = str(err.value)
    assert "\n" not in msg and "broken_model.py" in msg and "RuntimeError: no CUDA on this machine" in msg
    assert sys.executable in msg and str(log) in msg
    assert "Traceback" in log.read_text()
    other = tmp_path / "other_model.py"
    other.write_text("def build():\n    pass\n")
    with pytest.raises(ModelError, match="has no 'nope'"):  # the SpecError text, forwarded
        WorkerModel(sys.executable, f"{other}:nope", {}, log_path=log)


def test_predict_that_raises_keeps_the_worker(model_file, frames, tmp_path):
    log = tmp_path / "w.log"
    with WorkerModel(sys.executable, f"{model_file}:build", {"mode": "raise"}, log_path=log) as w:
        for _ in range(2):  # the worker keeps serving after the error
            with pytest.raises(ModelError) as err:
                w.predict(frames[:1])
            msg = str(err.value)
            assert "\n" not in msg and "raised in predict: ValueError: cannot read frame sim:urban_grid" in msg
            assert "probe_model.py:" in msg and str(log) in msg
        assert w.alive
    text = log.read_text()
    assert "Traceback (most recent call last)" in text and "in predict" in text


def test_worker_that_dies_mid_run(model_file, frames, tmp_path):
    w = WorkerModel(sys.executable, f"{model_file}:build", {"mode": "exit"}, log_path=tmp_path / "w.log")
    w.predict(frames[:1])
    t0 = time.monotonic()
    with pytest.raises(ModelError, match=r"died during predict \(exit status 3\)") as err:
        w.predict(frames[:1])
    assert time.monotonic() - t0 < 5 and "\n" not in str(err.value)
    assert not w.alive and w._proc is not None and w._proc.returncode == 3  # reaped
    with pytest.raises(ModelError, match="not running"):
        w.predict(frames[:1])
    w.close()


def test_worker_that_hangs_is_killed(model_file, frames, tmp_path):
    w = WorkerModel(sys.executable, f"{model_file}:build", {"mode": "hang"}, timeout_s=2, log_path=tmp_path / "w.log")
    w.predict(frames[:1])
    pid, t0 = w.pid, time.monotonic()
    assert pid is not None
    with pytest.raises(ModelError, match=r"no reply to predict within timeout_s=2 s and was killed") as err:
        w.predict(frames[:1])
    assert 1.9 < time.monotonic() - t0 < 6 and "\n" not in str(err.value)
    assert _gone(pid)
    w.close()


def test_a_dropped_worker_is_reaped(model_file, tmp_path):
    w = WorkerModel(sys.executable, f"{model_file}:build", {})
    pid = w.pid
    assert pid is not None and not _gone(pid)
    del w
    gc.collect()
    assert _gone(pid)
    # ... and one left open when the interpreter exits (atexit)
    script = f"from bevcar.models.worker import WorkerModel\nw = WorkerModel({sys.executable!r}, {str(model_file) + ':build'!r}, {{}})\nprint(w.pid)\n"
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert _gone(int(done.stdout.strip()))


def test_message_format_checks():
    assert wire.PROTOCOL_VERSION == PROTOCOL_VERSION
    arrays = (("a", np.arange(5, dtype=np.float32)), ("b", np.ones((2, 3), np.uint8)), ("c", np.zeros((0, 19), np.float32)))
    blob = b"".join(bytes(b) for b in wire.encode("probs", {"x": 1}, arrays))
    n_header, n_payload = wire.parse_prefix(blob[: wire.PREFIX.size])
    text = blob[wire.PREFIX.size : wire.PREFIX.size + n_header]
    payload = bytearray(blob[wire.PREFIX.size + n_header :])
    header = wire.parse_header(text, n_payload)
    out = wire.unpack_arrays(header, payload)
    np.testing.assert_array_equal(out["a"], arrays[0][1])
    assert out["b"].shape == (2, 3) and out["c"].shape == (0, 19)
    big_endian = wire.encode("probs", {}, (("a", np.arange(3, dtype=">f8")),))
    assert json.loads(bytes(big_endian[0])[wire.PREFIX.size :])["arrays"][0]["dtype"] == "<f8"
    with pytest.raises(wire.WireError, match="version 2 where this side speaks version 1"):
        wire.parse_prefix(wire.PREFIX.pack(wire.MAGIC, 2, 0, 10, 0))
    with pytest.raises(wire.WireError, match="not a worker message"):
        wire.parse_prefix(b"hello world, I am a print!"[: wire.PREFIX.size])
    with pytest.raises(wire.WireError, match="payload has"):
        wire.parse_header(text, n_payload + 64)
    bad = json.loads(text)
    bad["arrays"][1]["shape"] = [2, 4]
    with pytest.raises(wire.WireError, match="declared, but shape"):
        wire.parse_header(json.dumps(bad).encode(), n_payload)
    bad = json.loads(text)
    bad["arrays"][0]["dtype"] = "|O"
    with pytest.raises(wire.WireError, match="dtype"):
        wire.parse_header(json.dumps(bad).encode(), n_payload)
    with pytest.raises(wire.WireError, match="object"):
        wire.encode("probs", {}, (("o", np.array([object()])),))


def test_example_readme_names_the_make_env_script():
    readme = (ROOT / "examples/worker_env/README.md").read_text()
    assert "make_env.py" in readme and "@ENV/bin/python" in readme
