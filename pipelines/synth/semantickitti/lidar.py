"""One HDL-64E velodyne scan of the world: points with a remission, spurious returns and ego returns.

The sensor's effects are those of the nuScenes rig's sweep (pipelines/synth/lidar_effects.py): returns lost with
range, on dark and specular surfaces and at grazing angles; mirror ghosts below the road; clutter
from rain and dust (a fraction ``noise_rate`` of the rays), mostly near the sensor; a few returns from
the ego's own body, here inside ``tacocc_prep.lidar.KITTI_EGO_BOX_MIN/MAX`` (the velodyne frame's car box). A scan is cast at one instant: no rolling shutter (a real spinning scan skews by up
to speed x 0.1 s, a few decimetres here), so poses and points agree exactly.

Remission (KITTI's 4th column, 0..1) comes from the surface class: a typical near-infrared reflectance
per raw id, brightened by the surface's albedo (lane markings stand out of the asphalt), times a
Lambertian incidence factor, times 10 % multiplicative noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...lidar import KITTI_EGO_BOX_MAX, KITTI_EGO_BOX_MIN
from .. import lidar_effects as fx
from ..meshes import Mesh
from ..render import RayCaster, is_foliage
from .rig import LIDAR_MAX_RANGE, LIDAR_MIN_RANGE
from .world import UNLABELED

FLAG_REAL, FLAG_NOISE, FLAG_EGO = 0, 1, 2
EGO_RETURNS = 30  # per scan
# Typical remission per raw id (road ~0.25, vegetation bright in the near infrared, signs retroreflective).
_REMISSION = np.full(256, 0.3)
for _raw, _r in {
    10: 0.28,
    11: 0.2,
    13: 0.32,
    15: 0.22,
    18: 0.3,
    20: 0.3,
    30: 0.2,
    31: 0.2,
    32: 0.22,
    40: 0.22,
    44: 0.24,
    48: 0.3,
    50: 0.3,
    51: 0.35,
    70: 0.45,
    71: 0.3,
    72: 0.38,
    80: 0.35,
    81: 0.9,
    99: 0.6,
}.items():
    _REMISSION[_raw] = _r


@dataclass
class VelodyneScan:
    points: np.ndarray  # (N, 4) float32 x, y, z, remission in the velodyne frame
    flags: np.ndarray  # (N,) uint8: 0 real return, 1 injected spurious return, 2 ego body
    raw: np.ndarray  # (N,) uint8 raw SemanticKITTI id of the surface hit (0 for noise / ego)
    ring: np.ndarray  # (N,) int64 laser index 0..63 (-1 for ego returns)
    effect: np.ndarray  # (N,) uint8: lidar_effects.EFFECT_* of an injected return, 0 otherwise


_ROAD = 40
_SPECULAR = np.zeros(256, bool)
_SPECULAR[[10, 13, 18, 20]] = True  # car, bus, truck, other-vehicle: paint and glass


def cast_hdl64(
    caster: RayCaster,
    velo_to_world: np.ndarray,
    dirs: np.ndarray,
    ring: np.ndarray,
    dynamic: Mesh,
    noise_rate: float,
    ego_returns: bool,
    rng: np.random.Generator,
    ghost_rate: float = 0.0,
) -> VelodyneScan:
    """Cast (N, 3) unit velodyne-frame rays from the sensor pose ``velo_to_world`` (4, 4), with the real
    sensor's effects (tacocc_prep.synth.lidar_effects): lost returns, mirror ghosts (``ghost_rate`` of the
    road's returns), clutter (``noise_rate`` of the rays)."""
    R, o = velo_to_world[:3, :3], velo_to_world[:3, 3]
    world_dirs = dirs @ R.T
    hits = caster.cast(o[None, :], world_dirs, dynamic)
    t = hits.t.copy()
    cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal, world_dirs))
    foliage = is_foliage(hits.albedo)
    valid = (t > LIDAR_MIN_RANGE) & (t < LIDAR_MAX_RANGE)
    valid &= fx.detected(t, hits.albedo, cos_inc, _SPECULAR[hits.cls], foliage, rng)
    lum = hits.albedo @ np.array([0.3, 0.59, 0.11])
    remission = _REMISSION[hits.cls] * (0.6 + 0.8 * lum) * (0.4 + 0.6 * cos_inc) * rng.uniform(0.9, 1.1, len(t))
    raw = np.where(valid, hits.cls, UNLABELED).astype(np.uint8)
    flags = np.zeros(len(t), np.uint8)
    effect = np.zeros(len(t), np.uint8)
    rays, total = fx.mirror_ghosts(
        caster,
        o,
        world_dirs,
        np.where(valid, t, np.inf),
        hits.normal,
        hits.cls == _ROAD,
        ghost_rate,
        dynamic,
        LIDAR_MAX_RANGE,
        rng,
    )
    t[rays] = total
    valid[rays] = np.isfinite(total)
    remission[rays] *= 0.3
    flags[rays], effect[rays], raw[rays] = FLAG_NOISE, fx.EFFECT_GHOST, UNLABELED
    spurious = (rng.random(len(t)) < noise_rate) & (effect == 0)
    far = np.where(valid, np.minimum(t, 40.0), 40.0)
    t = np.where(spurious, fx.clutter_ranges(far, rng), t)
    remission = np.where(spurious, rng.uniform(0.0, 0.12, len(t)), remission)
    flags[spurious], effect[spurious] = FLAG_NOISE, fx.EFFECT_CLUTTER
    raw[spurious] = UNLABELED
    keep = valid | spurious
    pts = [np.concatenate([dirs[keep] * t[keep, None], remission[keep, None]], axis=1)]
    flag_list, raw_list, ring_list, eff_list = [flags[keep]], [raw[keep]], [ring[keep]], [effect[keep]]
    if ego_returns:
        pts.append(ego_body_points(rng))
        flag_list.append(np.full(EGO_RETURNS, FLAG_EGO, np.uint8))
        raw_list.append(np.full(EGO_RETURNS, UNLABELED, np.uint8))
        ring_list.append(np.full(EGO_RETURNS, -1, np.int64))
        eff_list.append(np.zeros(EGO_RETURNS, np.uint8))
    points = np.concatenate(pts)
    points[:, 3] = np.clip(points[:, 3], 0.0, 1.0)
    return VelodyneScan(
        points.astype(np.float32),
        np.concatenate(flag_list),
        np.concatenate(raw_list),
        np.concatenate(ring_list),
        np.concatenate(eff_list),
    )


def ego_body_points(rng: np.random.Generator, count: int = EGO_RETURNS) -> np.ndarray:
    """(count, 4) returns from the ego's roof (the top 10 cm of the KITTI car box), velodyne frame."""
    lo, hi = np.asarray(KITTI_EGO_BOX_MIN, float), np.asarray(KITTI_EGO_BOX_MAX, float)
    p = rng.uniform(lo, hi, (count, 3))
    p[:, 2] = hi[2] - rng.uniform(0.0, 0.1, count)
    return np.concatenate([p, rng.uniform(0.0, 0.08, (count, 1))], axis=1)
