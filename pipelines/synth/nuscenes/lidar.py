"""One sweep of LIDAR_TOP, the nuScenes rig's HDL-32E: the cast rays with the real sensor's effects.

The effects themselves are shared with the SemanticKITTI layout's HDL-64E (``lidar_effects.py``); what is
nuScenes' here is the sensor's range, the classes that mirror or shine (nuScenes-Occupancy indices) and
the returns from the ego's roof inside this rig's ego box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import lidar_effects as fx
from ..meshes import Mesh
from ..render import RayCaster, is_foliage
from .rig import EGO_BOX_MAX, EGO_BOX_MIN, LIDAR_MAX_RANGE, lidar_to_ego


@dataclass
class LidarSweep:
    points: np.ndarray  # (N, 5) float32 x, y, z, intensity, ring in the LIDAR_TOP frame
    flags: np.ndarray  # (N,) uint8: 0 real return, 1 injected spurious return (clutter, mirror ghost), 2 ego body
    cls: np.ndarray  # (N,) uint8 class of the surface hit (255 for noise / ego)
    instance: np.ndarray  # (N,) int32
    effect: np.ndarray  # (N,) uint8: lidar_effects.EFFECT_* of an injected return, 0 otherwise


_ROAD = 11  # driveable_surface (tacocc.classes): wet asphalt mirrors
_SPECULAR = np.zeros(256, bool)
_SPECULAR[[3, 4, 5, 9, 10]] = True  # bus, car, construction_vehicle, trailer, truck: paint and glass


def cast_lidar(
    caster: RayCaster,
    lidar_to_global: np.ndarray,
    dirs_sensor: np.ndarray,
    ring: np.ndarray,
    dynamic: Mesh,
    noise_rate: float,
    ego_returns: bool,
    rng: np.random.Generator,
    ghost_rate: float = 0.0,
) -> LidarSweep:
    """One sweep of the HDL-32E: the cast rays with the real sensor's effects (tacocc_prep.synth.lidar_effects):
    returns lost with range, on dark and specular surfaces and at grazing angles; mirror ghosts below
    the road (a share ``ghost_rate`` of the road's returns); clutter from rain and dust (a share
    ``noise_rate`` of the rays), mostly near the sensor; and returns from the ego's own body."""
    R, o = lidar_to_global[:3, :3], lidar_to_global[:3, 3]
    world_dirs = dirs_sensor @ R.T
    hits = caster.cast(o[None, :], world_dirs, dynamic)
    t = hits.t.copy()
    cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal, world_dirs))
    foliage = is_foliage(hits.albedo)
    valid = (t > 1.0) & (t < LIDAR_MAX_RANGE)
    valid &= fx.detected(t, hits.albedo, cos_inc, _SPECULAR[hits.cls], foliage, rng)
    lum = hits.albedo @ np.array([0.3, 0.59, 0.11])
    intensity = np.clip(255 * (0.15 + 0.85 * lum) * (0.3 + 0.7 * cos_inc) * rng.uniform(0.85, 1.15, len(t)), 0, 255)
    flags = np.zeros(len(t), np.uint8)
    effect = np.zeros(len(t), np.uint8)
    cls, inst = hits.cls.copy(), hits.instance.copy()
    # mirror ghosts: a road return bounced to a facade or a car, placed beyond the road along the beam
    rays, total = fx.mirror_ghosts(
        caster,
        o,
        world_dirs,
        np.where(valid, t, np.inf),
        hits.normal,
        cls == _ROAD,
        ghost_rate,
        dynamic,
        LIDAR_MAX_RANGE,
        rng,
    )
    t[rays] = total
    valid[rays] = np.isfinite(total)
    intensity[rays] *= 0.3
    flags[rays], effect[rays] = 1, fx.EFFECT_GHOST
    cls[rays], inst[rays] = 255, -1
    # clutter: a raindrop or dust in the beam returns early
    spurious = (rng.random(len(t)) < noise_rate) & (effect == 0)
    far = np.where(valid, np.minimum(t, 40.0), 40.0)
    t = np.where(spurious, fx.clutter_ranges(far, rng), t)
    intensity = np.where(spurious, rng.uniform(0, 30, len(t)), intensity)
    flags[spurious], effect[spurious] = 1, fx.EFFECT_CLUTTER
    cls[spurious], inst[spurious] = 255, -1
    keep = valid | spurious
    pts = dirs_sensor[keep] * t[keep, None]
    out = [np.concatenate([pts, intensity[keep, None], ring[keep, None]], axis=1)]
    flag_list, cls_list, inst_list, eff_list = [flags[keep]], [cls[keep]], [inst[keep]], [effect[keep]]
    if ego_returns:
        out_e = _ego_body_points(lidar_to_global, rng)
        out.append(out_e)
        flag_list.append(np.full(len(out_e), 2, np.uint8))
        cls_list.append(np.full(len(out_e), 255, np.uint8))
        inst_list.append(np.full(len(out_e), -1, np.int32))
        eff_list.append(np.zeros(len(out_e), np.uint8))
    return LidarSweep(
        np.concatenate(out).astype(np.float32),
        np.concatenate(flag_list),
        np.concatenate(cls_list),
        np.concatenate(inst_list),
        np.concatenate(eff_list),
    )


def _ego_body_points(lidar_to_global: np.ndarray, rng: np.random.Generator, count: int = 40) -> np.ndarray:
    """Returns from the ego's own roof and bonnet, in the lidar frame (as sweeps in nuScenes have)."""
    lo, hi = np.asarray(EGO_BOX_MIN), np.asarray(EGO_BOX_MAX)
    p = rng.uniform(lo, hi, (count, 3))
    p[:, 2] = hi[2] - rng.uniform(0.0, 0.1, count)  # on the roof
    ego_to_lidar = np.linalg.inv(lidar_to_ego())
    pl = p @ ego_to_lidar[:3, :3].T + ego_to_lidar[:3, 3]
    ring = np.floor(rng.uniform(0, 8, count))
    return np.concatenate([pl, rng.uniform(0, 20, (count, 1)), ring[:, None]], axis=1)
