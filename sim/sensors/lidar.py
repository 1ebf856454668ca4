"""Synthetic nuScenes-like LIDAR_TOP sweeps (a rotating 32-beam Velodyne HDL-32E) from a WorldState.

Why: nuScenes tools read the lidar keyframe of every sample (devkit loaders, ``num_lidar_pts``
filters, lidar-based detectors), so a simulated nuScenes-format scene needs a real sweep of the
same scene the cameras and radars see, not an empty file.

Model (all randomness from the Generator passed in):

* **Beams**: 32 rings at the HDL-32E elevations, -30.67 ... +10.67 deg in 4/3 deg steps (ring 0
  the lowest), fired every ``azimuth_step_deg`` around the full circle (default 1/3 deg, about the
  HDL-32E's firing interval at nuScenes' 20 Hz: 1080 x 32 = 34,560 rays per revolution). The
  sweep is instantaneous at the keyframe (no rolling shutter, no ego motion within the sweep).
* **Geometry**: exactly what the cameras draw (:mod:`sim.sensors.camera`): the ground plane
  (world z = 0, as the camera renderer's ground) and the boxes of the vehicles and pedestrians
  (``camera._boxes_of``). A ray returns at its nearest hit within ``max_range_m``; rays that hit
  nothing (sky, ground beyond the range) return nothing. The ego's own body is not cast (its
  bounding box would hide most low beams; the sensor sits on a rack above the roof): the lowest
  ring reaches the ground about 3 m from the sensor.
* **Returns on vehicles** lie ``surface_inset_m`` below the box face they hit (the box is the
  body's bounding box; a real body's surface lies inside it, and annotated boxes enclose their
  points), so a return counts as inside its box in the devkit's ``points_in_box`` test.
* **Noise**: Gaussian range noise (``range_noise_m``); a random ``dropout`` fraction of returns is
  lost, and so are grazing hits (cosine of incidence below ``min_cos_incidence``).
* **Intensity**: nuScenes-like 0..255, ``255 * reflectivity * cos(incidence)`` times a little
  multiplicative noise; reflectivity by surface (ground, car, large vehicle, two-wheeler,
  pedestrian).

Output: (N, 5) float32 ``x, y, z, intensity, ring`` in the LIDAR_TOP sensor frame, the layout of
the nuScenes ``.pcd.bin`` files (devkit ``LidarPointCloud.from_file``). The mount
(:func:`rig_lidar`) is the nuScenes n015 vehicle's LIDAR_TOP calibration, the vehicle of the
camera set in ``bevcontract/nuscenes_rig.json`` (which holds no lidar record): x right,
y forward, z up, 1.84 m above the ground.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bevcontract import invert_rigid, make_rigid, quaternion_wxyz_to_matrix
from sim.sensors.camera import _boxes_of
from sim.world.state import WorldState

#: LIDAR_TOP of the nuScenes n015 vehicle (calibrated_sensor, sensor -> ego): translation (m) and
#: rotation (w, x, y, z), about -90 deg of yaw, so the sensor's x points right and y forward.
LIDAR_TOP_TRANSLATION_M: tuple[float, float, float] = (0.943713, 0.0, 1.84023)
LIDAR_TOP_ROTATION_WXYZ: tuple[float, float, float, float] = (
    0.7077955119163518,
    -0.006492242056004365,
    0.010646214713995808,
    -0.7063073142877817,
)
#: The 32 beam elevations of the Velodyne HDL-32E, lowest first (ring index order).
HDL32E_ELEVATIONS_DEG: tuple[float, ...] = tuple(
    float(v) for v in np.round(-30.67 + np.arange(32) * (41.34 / 31), 4)
)
#: Fields of a nuScenes lidar .pcd.bin record (float32 each).
LIDAR_FIELDS: tuple[str, ...] = ("x", "y", "z", "intensity", "ring")


#: The 8 corners of the unit box standing on its origin (the cameras' box frame).
_UNIT_BOX = np.array(
    [[sx, sy, sz] for sx in (-0.5, 0.5) for sy in (-0.5, 0.5) for sz in (0.0, 1.0)], np.float64
)


def rig_lidar() -> NDArray[np.float64]:
    """(4, 4) ego_T_lidar of the LIDAR_TOP mount (module docstring)."""
    return make_rigid(
        quaternion_wxyz_to_matrix(list(LIDAR_TOP_ROTATION_WXYZ)),
        np.array(LIDAR_TOP_TRANSLATION_M),
    )


@dataclass(frozen=True)
class LidarConfig:
    """Parameters of the synthetic HDL-32E (see the module docstring)."""

    elevations_deg: tuple[float, ...] = HDL32E_ELEVATIONS_DEG
    #: azimuth between two firings (the HDL-32E at 20 Hz: about 1/3 deg)
    azimuth_step_deg: float = 1.0 / 3.0
    #: returns beyond this range are lost (the HDL-32E's quoted range is 80-100 m)
    max_range_m: float = 80.0
    min_range_m: float = 1.0
    range_noise_m: float = 0.02
    #: depth of a vehicle return below the box face it hits (at most half the ray's chord)
    surface_inset_m: float = 0.04
    dropout: float = 0.02
    min_cos_incidence: float = 0.02
    #: reflectivity of the surfaces (intensity = 255 * reflectivity * cos(incidence))
    ground_reflectivity: float = 0.06
    car_reflectivity: float = 0.22
    large_vehicle_reflectivity: float = 0.3
    two_wheeler_reflectivity: float = 0.15
    pedestrian_reflectivity: float = 0.12
    intensity_noise: float = 0.1


def _reflectivity(category: str, cfg: LidarConfig) -> float:
    if category.startswith("human"):
        return cfg.pedestrian_reflectivity
    if category.startswith(("vehicle.bicycle", "vehicle.motorcycle")):
        return cfg.two_wheeler_reflectivity
    large = ("vehicle.truck", "vehicle.bus", "vehicle.trailer", "vehicle.construction")
    if category.startswith(large):
        return cfg.large_vehicle_reflectivity
    return cfg.car_reflectivity


class LidarSimulator:
    """The LIDAR_TOP sensor; call :meth:`simulate` once per keyframe.

    The ray directions are fixed per sensor (precomputed); per frame, each box is tested only
    against the rays of the azimuth sector it covers, which keeps a sweep at a few milliseconds.
    """

    def __init__(
        self, ego_T_lidar: NDArray[np.floating] | None = None, config: LidarConfig = LidarConfig()
    ) -> None:
        self.ego_T_lidar = (
            rig_lidar() if ego_T_lidar is None else np.asarray(ego_T_lidar, np.float64)
        )
        if self.ego_T_lidar.shape != (4, 4):
            raise ValueError(f"ego_T_lidar must be (4, 4), got {self.ego_T_lidar.shape}")
        if not config.azimuth_step_deg > 0:
            raise ValueError(f"azimuth_step_deg must be > 0, got {config.azimuth_step_deg}")
        self.config = config
        n_az = max(1, round(360.0 / config.azimuth_step_deg))
        #: (A,) firing azimuths in the sensor frame, radians in [-pi, pi), increasing
        self.azimuths = -np.pi + (np.arange(n_az) + 0.5) * (2 * np.pi / n_az)
        elev = np.deg2rad(np.asarray(config.elevations_deg, np.float64))
        ce = np.cos(elev)[:, None]
        #: (R, A, 3) unit ray directions in the sensor frame, ring-major
        self.rays = np.stack(
            [
                ce * np.cos(self.azimuths)[None],
                ce * np.sin(self.azimuths)[None],
                np.broadcast_to(np.sin(elev)[:, None], (len(elev), n_az)),
            ],
            axis=-1,
        )

    def simulate(self, world: WorldState, rng: np.random.Generator) -> NDArray[np.float32]:
        """(N, 5) float32 returns ``x, y, z, intensity, ring`` in the sensor frame."""
        cfg = self.config
        n_r, n_a = self.rays.shape[:2]
        world_T_lidar = np.asarray(world.ego.world_T_ego, np.float64) @ self.ego_T_lidar
        R, o = world_T_lidar[:3, :3], world_T_lidar[:3, 3]
        d = self.rays.reshape(-1, 3) @ R.T  # (R*A, 3) world directions
        # ground plane z = 0 (the cameras' ground)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_best = np.where(d[:, 2] < -1e-9, -o[2] / d[:, 2], np.inf)
        cos_inc = np.abs(d[:, 2]).copy()
        refl = np.full(len(d), cfg.ground_reflectivity)
        inset = np.zeros(len(d))
        lidar_T_world = invert_rigid(world_T_lidar)
        for box in _boxes_of(world):
            cols = self._sector(box.world_T_box, box.dims, lidar_T_world)
            if cols is None:
                continue
            idx = (np.arange(n_r)[:, None] * n_a + cols[None, :]).ravel()
            hit, t_in, t_out, cos_b = _ray_box(o, d[idx], box.world_T_box, box.dims)
            better = hit & (t_in < t_best[idx])
            j = idx[better]
            t_best[j] = t_in[better]
            cos_inc[j] = cos_b[better]
            refl[j] = _reflectivity(box.category, cfg)
            # surface_inset_m deep below the face hit (along the ray: / cos, capped), at most
            # half way through the box
            along = cfg.surface_inset_m / np.maximum(cos_b[better], 0.1)
            inset[j] = np.minimum(along, 0.5 * (t_out[better] - t_in[better]))
        ok = (t_best >= cfg.min_range_m) & (t_best <= cfg.max_range_m)
        ok &= cos_inc >= cfg.min_cos_incidence
        ok &= rng.random(len(d)) >= cfg.dropout
        k = np.flatnonzero(ok)
        r = t_best[k] + inset[k]
        noise = rng.normal(0.0, cfg.range_noise_m, len(k))
        # vehicle returns stay inside their box: noise at most moves them to its surface
        r = np.where(inset[k] > 0, r + np.clip(noise, -inset[k] * 0.75, inset[k] * 0.75), r + noise)
        xyz = self.rays.reshape(-1, 3)[k] * r[:, None]
        gain = np.clip(1.0 + cfg.intensity_noise * rng.standard_normal(len(k)), 0.0, None)
        intensity = np.clip(np.round(255.0 * refl[k] * cos_inc[k] * gain), 0, 255)
        ring = (k // n_a).astype(np.float64)
        return np.concatenate([xyz, intensity[:, None], ring[:, None]], axis=1).astype(np.float32)

    def _sector(
        self,
        world_T_box: NDArray[np.float64],
        dims: NDArray[np.float64],
        lidar_T_world: NDArray[np.float64],
    ) -> NDArray[np.int64] | None:
        """Azimuth columns whose rays may hit the box (None: out of range)."""
        length, width = float(dims[0]), float(dims[1])
        corners_w = (_UNIT_BOX * dims) @ world_T_box[:3, :3].T + world_T_box[:3, 3]
        c = corners_w @ lidar_T_world[:3, :3].T + lidar_T_world[:3, 3]
        ctr = c.mean(0)
        half_diag = 0.5 * float(np.hypot(length, width))
        if np.hypot(ctr[0], ctr[1]) - half_diag > self.config.max_range_m:
            return None
        n_a = len(self.azimuths)
        if np.hypot(ctr[0], ctr[1]) <= half_diag + 0.5:  # around the sensor: every column
            return np.arange(n_a)
        a0 = float(np.arctan2(ctr[1], ctr[0]))
        rel = (np.arctan2(c[:, 1], c[:, 0]) - a0 + np.pi) % (2 * np.pi) - np.pi
        step = 2 * np.pi / n_a
        lo = int(np.floor((a0 + rel.min() + np.pi) / step)) - 1
        hi = int(np.ceil((a0 + rel.max() + np.pi) / step)) + 1
        return np.arange(lo, hi + 1) % n_a


def _ray_box(
    o: NDArray[np.float64],
    d: NDArray[np.float64],
    world_T_box: NDArray[np.float64],
    dims: NDArray[np.float64],
) -> tuple[NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Slab test of rays ``o + t d`` (world) against a box standing on its frame's origin.

    The box spans x in +-length/2, y in +-width/2, z in 0..height of ``world_T_box`` (the
    cameras' box frame). Returns (hit from outside, entry t, exit t, |cos| of the incidence on
    the entry face).
    """
    Rb, tb = world_T_box[:3, :3], world_T_box[:3, 3]
    ob = (o - tb) @ Rb  # origin in the box frame
    db = d @ Rb
    lo = np.array([-dims[0] / 2, -dims[1] / 2, 0.0])
    hi = np.array([dims[0] / 2, dims[1] / 2, dims[2]])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - ob) / db, (hi - ob) / db
    par = db == 0  # parallel to a slab: inside it for every t, or for none
    inside = (ob >= lo) & (ob <= hi)
    tmin = np.where(par, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    tmax = np.where(par, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    axis = np.argmax(tmin, axis=1)
    t_in, t_out = tmin.max(1), tmax.min(1)
    hit = (t_in > 0) & (t_out > t_in)
    cos = np.abs(db[np.arange(len(db)), axis])
    return hit, t_in, t_out, cos


def simulate_lidar(
    world: WorldState, rng: np.random.Generator, config: LidarConfig = LidarConfig()
) -> NDArray[np.float32]:
    """One LIDAR_TOP sweep of ``world`` (convenience wrapper of :class:`LidarSimulator`)."""
    return LidarSimulator(config=config).simulate(world, rng)
