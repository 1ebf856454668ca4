"""radar-ipm: a rule-based radar + inverse-perspective-mapping BEV baseline (no network, no torch).

A worked example of a model that is not BEVCar behind the testbed's model protocol
(``bevcontract.model``): it needs numpy, OpenCV and the contract module only.

* ``vehicle`` from radar. Every return is weighted by how vehicle-like it is: moving (ground speed
  from ``vx_comp, vy_comp`` or a moving ``dyn_prop``), stopped (``dyn_prop`` 7), or static with a
  high RCS (static returns must also be unambiguous and valid; off by default, as static clutter
  is by far the most common return). Returns whose false-alarm class ``pdh0`` is above
  ``max_pdh0`` are dropped (multipath ghosts). Each kept return is moved forward by its own radial velocity times its sweep
  lag (the accumulated sweeps then line up on the keyframe), pushed away from its radar by
  ``centre_shift_m`` (a radar sees the near face of a car, the footprint lies behind it) and
  splatted into the grid as an elongated Gaussian. Evidence adds up in log-odds-like units, so the
  probability grows with the number of returns: ``p = 1 - exp(-vehicle_gain * sum_i k_i w_i)``
  with ``w_i = -log(1 - weight_i)``.
* ``drivable_area`` (and ``walkway``) by IPM from the six cameras. Every BEV cell centre (a few
  sub-samples per cell) is put on the ground plane (ego z = 0), projected into the camera that sees
  it most centrally and its colour sampled (images taller than ``work_height`` are area-averaged
  down first). Road is what is grey (little green, blue or red excess) and about as bright as the
  road in the ego's own lane (a per-frame reference: the geometric mean of the median brightness
  ahead of and behind the car, since head lamps light only the road ahead), so day, rain and
  night differ only in that reference; clearly brighter grey is walkway, darker is unlit ground.
  Cells no camera sees (right around the car) take the value of the nearest seen cell. The
  cell -> pixel lookup is built once per calibration (cached on the calibration arrays' bytes).
  Cells that carry a radar vehicle are drivable too (cars stand on the road, and the camera sees
  the car, not the road, there).

Usage::

    python -m bevcar.robustness --model examples/radar_ipm/radar_ipm.py:build --corruption night
    python -m bevcar.robustness --model examples/radar_ipm/radar_ipm.py:build --model-arg centre_shift_m=1.5

Every factory argument of :func:`build` is a number (strings such as ``"1.5"`` are converted).
"""

import hashlib
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from bevcontract import DEFAULT_GRID, RADAR_FIELD_INDEX, SensorFrame, invert_rigid
from bevcontract.model import ModelNeeds

__version__ = "0.1.0"

_F = RADAR_FIELD_INDEX
_Z, _X = DEFAULT_GRID.Z, DEFAULT_GRID.X
_CELL_M = float(DEFAULT_GRID.voxel_size_m[0])
#: nuScenes dyn_prop codes of moving returns (0 moving, 2 oncoming, 6 crossing moving) and of a
#: stopped object (7: was moving, now stationary).
_MOVING_DYN = (0, 2, 6)
_STOPPED_DYN = 7
#: The reference road patch in the ego frame: |y| below the half width, x in the range (metres).
_REF_HALF_WIDTH_M = 1.5
_REF_FRONT_X_M = (2.0, 15.0)
_REF_BACK_X_M = (-15.0, -2.0)
#: Calibration lookups kept (one per rig and image size; a run rarely has more than one or two).
_LUT_CACHE_SIZE = 8


@dataclass(frozen=True)
class RadarIPMParams:
    """All rules' parameters (the factory arguments of :func:`build`; all numbers).

    Vehicle (radar):
        w_moving: weight (0..1) of a moving return.
        w_stopped: weight of a return with dyn_prop 7 (stopped).
        w_static: peak weight of a static return, scaled by a logistic in its RCS around
            ``static_rcs_db`` (static clutter is by far the most common return; 0 turns it off).
        static_rcs_db: RCS (dBsm) at which a static return gets half of ``w_static``.
        min_speed_mps: ground speed above which a return counts as moving.
        max_pdh0: returns with a false-alarm class ``pdh0`` above this are dropped.
        centre_shift_m: returns are moved this far away from their radar (to the footprint centre).
        blob_length_m, blob_width_m: 1-sigma of the Gaussian splat along the grid's forward and
            lateral axes (most traffic drives along the ego's road).
        vehicle_gain: scales the summed evidence before ``p = 1 - exp(-gain * evidence)``.
    Drivable area and walkway (cameras):
        green_max: largest green excess (G - (R + B) / 2) / (mean + 10) that still reads as grey
            (grass is green in every light).
        blue_max, red_max: the same for blue and red excess (car glass is blue-grey, bodies are
            coloured; street light is warm, so red gets more room).
        road_lo, road_hi: brightness band of road, as a fraction of the reference road brightness
            next to the ego; brighter grey than ``road_hi`` is walkway.
        walkway_hi: brightness (fraction of the reference) above which grey is too bright even
            for walkway (lane paint, kerbs).
        soft_green, soft_bright: widths of the logistic edges of those thresholds.
        absolute_tint: > 0 applies the green / blue / red excess tests above; 0 turns them off
            (a switch, not a weight).
        chroma_max: > 0 adds a relative colour test: a sample's chromaticity must lie within this
            distance of the ego lane's (median of the reference patches); 0 (default) turns it off.
        soft_chroma: width of that test's logistic edge.
        smooth_m: 1-sigma of the Gaussian that smooths the map scores in the grid.
        vehicle_fills_road: a radar vehicle of probability p makes its cells at least
            ``vehicle_fills_road * p`` drivable (0 turns it off).
        work_height: images taller than this are downscaled (area average, integer factor) first.
        subsamples: samples per cell along each axis (2: four samples per 0.5 m cell).
    """

    w_moving: float = 0.9
    w_stopped: float = 0.8
    w_static: float = 0.0
    static_rcs_db: float = 12.0
    min_speed_mps: float = 0.5
    max_pdh0: int = 1
    centre_shift_m: float = 2.0
    blob_length_m: float = 1.3
    blob_width_m: float = 0.5
    vehicle_gain: float = 0.3
    green_max: float = 0.10
    blue_max: float = 0.15
    red_max: float = 0.6
    road_lo: float = 0.3
    road_hi: float = 1.5
    walkway_hi: float = 3.0
    soft_green: float = 0.03
    soft_bright: float = 0.15
    smooth_m: float = 1.0
    absolute_tint: float = 1.0
    chroma_max: float = 0.0
    soft_chroma: float = 0.03
    vehicle_fills_road: float = 1.0
    work_height: int = 256
    subsamples: int = 2

    def checked(self) -> "RadarIPMParams":
        """Self if every value is in range, else a ValueError naming the parameter."""
        unit = ("w_moving", "w_stopped", "w_static", "vehicle_fills_road")
        for name in unit:
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"radar-ipm: {name} must lie in [0, 1], got {v}")
        positive = ("blob_length_m", "blob_width_m", "vehicle_gain", "green_max", "blue_max", "red_max", "road_hi",
                    "walkway_hi", "soft_green", "soft_bright", "soft_chroma", "work_height", "subsamples")  # fmt: skip
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"radar-ipm: {name} must be > 0, got {getattr(self, name)}")
        nonneg = ("min_speed_mps", "max_pdh0", "centre_shift_m", "road_lo", "smooth_m", "absolute_tint", "chroma_max")
        for name in nonneg:
            if getattr(self, name) < 0:
                raise ValueError(f"radar-ipm: {name} must be >= 0, got {getattr(self, name)}")
        if not self.road_lo < self.road_hi < self.walkway_hi:
            raise ValueError(
                f"radar-ipm: need road_lo < road_hi < walkway_hi, got {self.road_lo}, {self.road_hi}, "
                f"{self.walkway_hi}"
            )
        if self.work_height < 16 or self.subsamples > 8:
            raise ValueError("radar-ipm: work_height must be >= 16 and subsamples <= 8")
        return self


def _convert(name: str, value: Any, kind: type) -> Any:
    """``value`` (a number or a string from ``--model-arg``) as ``kind``, or a clear ValueError."""
    if isinstance(value, bool):
        raise ValueError(f"radar-ipm: {name} must be a number, got {value!r}")
    if isinstance(value, str):
        text = value.strip()
        try:
            return kind(text) if kind is float else int(text, 10)
        except ValueError:
            pass
        try:  # "2.0" for an int parameter
            f = float(text)
        except ValueError:
            raise ValueError(f"radar-ipm: {name}={value!r} is not a number ({kind.__name__})") from None
        value = f
    if isinstance(value, (int, float, np.integer, np.floating)) and np.isfinite(value):
        if kind is int:
            if float(value) != int(value):
                raise ValueError(f"radar-ipm: {name} must be a whole number, got {value!r}")
            return int(value)
        return float(value)
    raise ValueError(f"radar-ipm: {name} must be a finite {kind.__name__}, got {value!r}")


def params_from_kwargs(kwargs: Mapping[str, Any]) -> RadarIPMParams:
    """Factory arguments (numbers or strings) -> checked :class:`RadarIPMParams`."""
    kinds = {f.name: (int if f.type in ("int", int) else float) for f in fields(RadarIPMParams)}
    unknown = sorted(set(kwargs) - set(kinds))
    if unknown:
        raise TypeError(f"radar-ipm: unknown argument(s) {unknown}; known: {sorted(kinds)}")
    values = {k: _convert(k, v, kinds[k]) for k, v in kwargs.items()}
    return replace(RadarIPMParams(), **values).checked()


# --- IPM lookup --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _GroundLUT:
    """Where every ground sample of the grid lies in the (downscaled) stacked camera images."""

    map_u: NDArray[np.float32]  # (S * Z, X) column in the stacked working image
    map_v: NDArray[np.float32]  # (S * Z, X) row in the stacked working image (camera i: + i * h)
    fill_index: tuple[NDArray[np.intp], NDArray[np.intp]]  # nearest seen cell of every cell
    seen: NDArray[np.bool_]  # (Z, X) every sample of the cell is in some image
    near: tuple[NDArray[np.bool_], NDArray[np.bool_]]  # (Z, X) the ego's lane ahead and behind it
    work_hw: tuple[int, int]
    factor: int
    n_sub: int


def _lut_key(frame: SensorFrame, p: RadarIPMParams) -> bytes:
    h = hashlib.sha1()
    for arr in (frame.pix_T_cam, frame.ego_T_cam):
        h.update(np.ascontiguousarray(arr, np.float64).tobytes())
    h.update(np.asarray([*frame.image_hw, len(frame.images), p.work_height, p.subsamples], np.int64).tobytes())
    return h.digest()


def _build_lut(frame: SensorFrame, p: RadarIPMParams) -> _GroundLUT:
    H, W = frame.image_hw
    n_cam = len(frame.images)
    factor = max(1, -(-H // p.work_height))  # integer downscale: exact area averages
    h, w = max(1, H // factor), max(1, W // factor)
    # ground_scores crops to (h * factor, w * factor) and area-averages factor x factor blocks, so
    # a native pixel centre u lands at (u + 0.5) / factor - 0.5 (also when H, W are not multiples)
    sx = sy = 1.0 / factor
    sub = int(p.subsamples)
    offs = ((np.arange(sub) + 0.5) / sub - 0.5) * _CELL_M
    oz, ox = np.meshgrid(offs, offs, indexing="ij")
    x_ref, z_ref = DEFAULT_GRID.cell_centres_ref()
    X = x_ref[None, None, :] + ox.reshape(-1)[:, None, None]  # (S, 1, X)
    Zr = z_ref[None, :, None] + oz.reshape(-1)[:, None, None]  # (S, Z, 1)
    X, Zr = np.broadcast_arrays(X, Zr)
    ego_T_ref = np.asarray(frame.ego_T_ref(), np.float64)
    R, t = ego_T_ref[:3, :3], ego_T_ref[:3, 3]
    # the reference-frame height (y, down) at which the cell's vertical column meets ego z = 0
    Y = -(R[2, 0] * X + R[2, 2] * Zr + t[2]) / R[2, 1]
    ego = np.stack([X, Y, Zr], -1) @ R.T + t  # (S, Z, X, 3)
    best = np.full(X.shape, np.inf)
    map_u = np.full(X.shape, -1.0, np.float32)
    map_v = np.full(X.shape, -1.0, np.float32)
    for i in range(n_cam):
        cam_T_ego = invert_rigid(frame.ego_T_cam[i])
        pc = ego @ cam_T_ego[:3, :3].T + cam_T_ego[:3, 3]
        K = frame.pix_T_cam[i]
        depth = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * pc[..., 0] / depth + K[0, 2]
            v = K[1, 1] * pc[..., 1] / depth + K[1, 2]
        # pixel centres of the native image -> pixel centres of the downscaled one
        u = (u + 0.5) * sx - 0.5
        v = (v + 0.5) * sy - 0.5
        ok = (depth > 0.3) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
        score = np.abs(u - 0.5 * (w - 1)) / w  # the most central view of a cell wins
        take = ok & (score < best)
        best[take] = score[take]
        map_u[take] = u[take]
        map_v[take] = v[take] + i * h
    seen = np.isfinite(best).all(axis=0)
    if seen.any():
        _, idx = ndimage.distance_transform_edt(~seen, return_indices=True)
        fill_index = (idx[0].astype(np.intp), idx[1].astype(np.intp))
    else:
        rr, cc = np.indices((_Z, _X))
        fill_index = (rr.astype(np.intp), cc.astype(np.intp))
    # the reference patches: the ego's lane ahead of and behind the car, where seen
    rc = np.indices((_Z, _X)).reshape(2, -1).T.astype(np.float64)
    ego_c = DEFAULT_GRID.rowcol_to_ego(rc, ego_T_ref)
    lane = np.abs(ego_c[:, 1]) < _REF_HALF_WIDTH_M
    front = (lane & (ego_c[:, 0] > _REF_FRONT_X_M[0]) & (ego_c[:, 0] < _REF_FRONT_X_M[1])).reshape(_Z, _X)
    back = (lane & (ego_c[:, 0] > _REF_BACK_X_M[0]) & (ego_c[:, 0] < _REF_BACK_X_M[1])).reshape(_Z, _X)
    return _GroundLUT(
        map_u.reshape(-1, _X), map_v.reshape(-1, _X), fill_index, seen, (front & seen, back & seen), (h, w), factor,
        sub * sub
    )


def _sigmoid(x: NDArray[np.float32]) -> NDArray[np.float32]:
    return (0.5 * (1.0 + np.tanh(0.5 * x))).astype(np.float32)


class RadarIPM:
    """The radar + IPM baseline as a :class:`bevcontract.model.BEVModel`."""

    name = "radar-ipm"
    needs = ModelNeeds(cameras=True, radar=True, image_hw=None)

    channels: tuple[str, ...] = ("drivable_area", "walkway", "vehicle")

    def __init__(self, params: RadarIPMParams = RadarIPMParams()) -> None:
        self.params = params.checked()
        self._luts: OrderedDict[bytes, _GroundLUT] = OrderedDict()

    def provenance(self) -> dict[str, Any]:
        return {"model": "radar-ipm", "version": __version__, "params": asdict(self.params),
                "channels": list(self.channels)}  # fmt: skip

    def reset(self, seed: int) -> None:  # single-frame and deterministic: nothing to reset
        return None

    # -- cameras ------------------------------------------------------------------------------------

    def _lut(self, frame: SensorFrame) -> _GroundLUT:
        key = _lut_key(frame, self.params)
        lut = self._luts.get(key)
        if lut is None:
            lut = _build_lut(frame, self.params)
            self._luts[key] = lut
            while len(self._luts) > _LUT_CACHE_SIZE:
                self._luts.popitem(last=False)
        else:
            self._luts.move_to_end(key)
        return lut

    def ground_scores(self, frame: SensorFrame) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """(road, walkway) scores (Z, X) in [0, 1] from the cameras, before the radar fill."""
        p = self.params
        lut = self._lut(frame)
        h, w = lut.work_hw
        images = np.asarray(frame.images)
        if lut.factor > 1:
            images = [
                cv2.resize(im[: h * lut.factor, : w * lut.factor], (w, h), interpolation=cv2.INTER_AREA)
                for im in images
            ]
        stack = np.ascontiguousarray(np.concatenate(list(images), axis=0))
        samples = cv2.remap(stack, lut.map_u, lut.map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        s = samples.reshape(lut.n_sub, _Z, _X, 3).astype(np.float32)
        lum = s.mean(axis=-1)
        norm = 1.0 / (lum + 10.0)
        green = (s[..., 1] - 0.5 * (s[..., 0] + s[..., 2])) * norm
        blue = (s[..., 2] - 0.5 * (s[..., 0] + s[..., 1])) * norm
        red = (s[..., 0] - 0.5 * (s[..., 1] + s[..., 2])) * norm
        grey = (
            _sigmoid((p.green_max - green) / p.soft_green)
            * _sigmoid((p.blue_max - blue) / p.soft_green)
            * _sigmoid((p.red_max - red) / p.soft_green)
        ) if p.absolute_tint > 0 else np.ones_like(lum)
        if p.chroma_max > 0:
            # relative colour: the distance of the chromaticity to the ego lane's (median over both
            # patches: a car in the lane is a minority)
            both = lut.near[0] | lut.near[1]
            chroma = (s - lum[..., None]) * norm[..., None]
            ref_c = np.median(chroma.mean(axis=0)[both], axis=0) if both.sum() >= 8 else np.zeros(3, np.float32)
            dist = np.sqrt(((chroma - ref_c) ** 2).sum(axis=-1))
            grey = grey * _sigmoid((p.chroma_max - dist) / p.soft_chroma)
        # reference brightness: the grey cells of the ego's own lane (the ego stands on road)
        lum_c = lum.mean(axis=0)
        is_grey = grey.mean(axis=0) > 0.5
        refs = []
        for patch in lut.near:  # ahead and behind: head lamps light only the road ahead
            cells = patch & is_grey
            if cells.sum() >= 8:
                refs.append(float(np.median(lum_c[cells])))
        ref = float(np.exp(np.mean(np.log(np.maximum(refs, 1.0))))) if refs else float(np.median(lum_c))
        rel = lum / max(ref, 4.0)
        above_lo = _sigmoid((rel - p.road_lo) / p.soft_bright)
        below_hi = _sigmoid((p.road_hi - rel) / p.soft_bright)
        below_top = _sigmoid((p.walkway_hi - rel) / p.soft_bright)
        road = (grey * above_lo * below_hi).mean(axis=0)
        walk = (grey * (1.0 - below_hi) * below_top).mean(axis=0)
        if not lut.seen.all():
            road, walk = road[lut.fill_index], walk[lut.fill_index]
        if p.smooth_m > 0:
            sig = p.smooth_m / _CELL_M
            road = cv2.GaussianBlur(road, (0, 0), sig, borderType=cv2.BORDER_REPLICATE)
            walk = cv2.GaussianBlur(walk, (0, 0), sig, borderType=cv2.BORDER_REPLICATE)
        return np.clip(road, 0.0, 1.0), np.clip(walk, 0.0, 1.0)

    # -- radar --------------------------------------------------------------------------------------

    def vehicle_prob(self, frame: SensorFrame) -> NDArray[np.float32]:
        """(Z, X) vehicle probability from the radar returns (all zeros without returns)."""
        p = self.params
        pts = np.asarray(frame.radar.points, np.float64)
        out = np.zeros((_Z, _X), np.float32)
        if len(pts) == 0:
            return out
        sensor = np.asarray(frame.radar.sensor, np.intp)
        E = np.asarray(frame.ego_T_radar, np.float64)[sensor]
        v_ground = np.einsum("nij,nj->ni", E[:, :2, :2], pts[:, [_F["vx_comp"], _F["vy_comp"]]])
        speed = np.hypot(v_ground[:, 0], v_ground[:, 1])
        dyn = np.rint(pts[:, _F["dyn_prop"]]).astype(np.int64)
        moving = (speed > p.min_speed_mps) | np.isin(dyn, _MOVING_DYN)
        clean = (pts[:, _F["invalid_state"]] == 0) & (pts[:, _F["ambig_state"]] == 3)
        rcs_term = 1.0 / (1.0 + np.exp(-(pts[:, _F["rcs"]] - p.static_rcs_db)))
        weight = np.where(
            moving, p.w_moving, np.where(dyn == _STOPPED_DYN, p.w_stopped, p.w_static * rcs_term * clean)
        )
        weight = np.where(pts[:, _F["pdh0"]] <= p.max_pdh0, weight, 0.0)
        keep = weight > 1e-6
        if not keep.any():
            return out
        pts, E, v_ground, weight = pts[keep], E[keep], v_ground[keep], weight[keep]
        xy = pts[:, :2] + v_ground * pts[:, [_F["time"]]]  # earlier sweeps moved on to the keyframe
        away = xy - E[:, :2, 3]
        away /= np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-6)
        xy = xy + p.centre_shift_m * away
        xyz = np.concatenate([xy, np.zeros((len(xy), 1))], axis=1)
        rc = DEFAULT_GRID.ego_to_rowcol(xyz, frame.ego_T_ref())
        r = np.floor(rc[:, 0] + 0.5).astype(np.intp)
        c = np.floor(rc[:, 1] + 0.5).astype(np.intp)
        ok = (r >= 0) & (r < _Z) & (c >= 0) & (c < _X)
        if not ok.any():
            return out
        evidence = np.zeros((_Z, _X), np.float64)
        np.add.at(evidence, (r[ok], c[ok]), -np.log1p(-np.minimum(weight[ok], 0.999)))
        sz, sx = p.blob_length_m / _CELL_M, p.blob_width_m / _CELL_M  # rows forward, columns right
        dens = cv2.GaussianBlur(evidence, (0, 0), sigmaX=sx, sigmaY=sz, borderType=cv2.BORDER_CONSTANT)
        dens *= 2.0 * np.pi * sz * sx  # a lone return peaks at its own evidence
        out[:] = 1.0 - np.exp(-p.vehicle_gain * np.maximum(dens, 0.0))
        return out

    # -- protocol -----------------------------------------------------------------------------------

    def predict_one(self, frame: SensorFrame) -> NDArray[np.float32]:
        veh = self.vehicle_prob(frame)
        road, walk = self.ground_scores(frame)
        if self.params.vehicle_fills_road > 0:
            road = np.maximum(road, self.params.vehicle_fills_road * veh)
        chans = {"drivable_area": road, "walkway": walk, "vehicle": veh}
        return np.stack([chans[c] for c in self.channels]).astype(np.float32)

    def predict(self, frames: Sequence[SensorFrame]) -> NDArray[np.float32]:
        """(B, len(channels), 200, 200) float32 probabilities in the contract grid."""
        frames = list(frames)
        if not frames:
            return np.zeros((0, len(self.channels), _Z, _X), np.float32)
        return np.stack([self.predict_one(f) for f in frames])


def build(**kwargs: Any) -> RadarIPM:
    """The factory (``--model examples/radar_ipm/radar_ipm.py:build``): every keyword is a field
    of :class:`RadarIPMParams` (numbers; strings such as ``"0.5"`` are converted)."""
    return RadarIPM(params_from_kwargs(kwargs))


def _main(argv: Sequence[str] | None = None) -> None:
    """Score the baseline on simulated frames (needs the testbed installed):
    ``python examples/radar_ipm/radar_ipm.py --frames 48``."""
    import argparse
    import time

    from bevcontract.model import expand_channels
    from bevcar.eval_frames import EvalFrames, eval_frames
    from metrics.iou import IoUAccumulator

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed (episode seeds start at 100000 + seed)")
    ap.add_argument("--conditions", default="day,rain,night")
    ap.add_argument("--image-hw", default="112,224", help="rendered camera size H,W")
    ap.add_argument("--model-arg", action="append", default=[], metavar="KEY=VALUE")
    ns = ap.parse_args(argv)
    model = build(**dict(a.split("=", 1) for a in ns.model_arg))
    hw = tuple(int(v) for v in ns.image_hw.split(","))
    source = EvalFrames(frames=ns.frames, seed=ns.seed, conditions=tuple(ns.conditions.split(",")))
    acc, times = IoUAccumulator(), []
    for frame, target in eval_frames(source, hw):  # type: ignore[arg-type]
        t0 = time.perf_counter()
        probs = model.predict([frame])[0]
        times.append(time.perf_counter() - t0)
        full = expand_channels(probs[None], model.channels)[0]  # NaN: not predicted
        acc.update(full, target, frame.condition, scene=frame.meta.get("scene"))
    res = acc.result()
    rows = [("all", res)] + [(c, r) for c, r in res["conditions"].items() if r and r.get("n_frames")]
    print(f"{acc.n_frames} frames at {hw[0]}x{hw[1]}, seed {ns.seed}; IoU % (dataset-level)")
    def pct(v: float | None) -> str:
        return "  n/a" if v is None else f"{v:5.1f}"

    for label, r in rows:
        print(f"  {label:5s} frames {r['n_frames']:3d}  vehicle {pct(r['vehicle_iou'])}  drivable "
              f"{pct(r['map_iou']['drivable_area'])}  walkway {pct(r['map_iou']['walkway'])}")
    print(f"  time per frame: median {1000 * np.median(times):.1f} ms, first (builds the lookup) "
          f"{1000 * times[0]:.1f} ms")


if __name__ == "__main__":
    _main()
