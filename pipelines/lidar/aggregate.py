"""Aggregate: the keyframe and the sweeps before it, in the keyframe's lidar frame.

The maths of the devkit's ``LidarPointCloud.from_file_multisweep`` (sweep sensor -> ego at the sweep's
pose -> global -> ego at the keyframe's pose -> keyframe sensor; time lag = keyframe time - sweep time
in seconds), without its silent ``remove_close``, and keeping for every point the file and row it came
from so that ground truth (or lidarseg) can be looked up. ``aggregate_refs`` works from plain file
references (what prep's worker processes get), ``aggregate_sweeps`` from the devkit's tables. One sweep's
rows are moved by ``sweep_into`` (numba, checking the columns in the same pass) or ``_transform_into``
(numpy, the columns checked on reading): the same float64 arithmetic, so the same float32 points.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol, Sequence, Tuple

import numpy as np

from tacocc.errors import DataError
from tacocc.geometry import invert_transform, pose_matrix

from . import compiled as numba_switch
from .compiled import _jit
from .config import LidarConfig
from .read import read_pcd_bin
from .sensor import check_columns

LIDAR_CHANNEL = "LIDAR_TOP"
POINT_FEATURES = ("x", "y", "z", "intensity", "time_lag")


@dataclass(frozen=True)
class LidarFileRef:
    """One lidar file and where its sensor was (tacocc_prep.nuscenes_reader.SweepRef has the same fields)."""

    path: str
    timestamp: int  # microseconds
    sensor_to_ego: np.ndarray  # (4, 4) the calibration
    ego_to_global: np.ndarray  # (4, 4) the ego pose at the file's timestamp


class _FileRefLike(Protocol):
    path: str
    timestamp: int
    sensor_to_ego: np.ndarray
    ego_to_global: np.ndarray


@dataclass(frozen=True)
class AggregatedSweeps:
    """The keyframe and its previous sweeps in the keyframe's LIDAR_TOP frame.

    ``points`` (N, 5) float32 x, y, z, intensity, time_lag (seconds, keyframe time - sweep time, so 0 for
    the keyframe's points); ``source_file`` (N,) int32 index into ``files``; ``source_index`` (N,) int32 row
    of the point in that file. Per file f (keyframe first, then older sweeps): ``files[f]`` its path (the
    sample_data filename, relative to the dataroot, from ``aggregate_sweeps``), ``time_lags[f]``,
    ``sweep_to_keyframe[f]`` (4, 4) its sensor frame -> the keyframe's sensor frame, and
    ``lidar_to_ego[f]`` (4, 4) its calibration (sensor -> ego).
    """

    sample_token: str
    points: np.ndarray
    source_file: np.ndarray
    source_index: np.ndarray
    files: Tuple[str, ...]
    time_lags: np.ndarray  # (F,) float64
    sweep_to_keyframe: np.ndarray  # (F, 4, 4) float64
    lidar_to_ego: np.ndarray  # (F, 4, 4) float64


def aggregate_refs(
    refs: Sequence[_FileRefLike], sample_token: str, cfg: LidarConfig = LidarConfig()
) -> AggregatedSweeps:
    """The first ``cfg.nsweeps`` of ``refs`` (the keyframe first, then earlier sweeps, newest first) in the
    keyframe's sensor frame: sweep sensor -> ego -> global at the sweep's pose -> the keyframe's ego ->
    the keyframe's sensor, as the devkit's ``from_file_multisweep``. Files are read with ``read_pcd_bin``
    (errors name the file and ``sample_token``). No point is dropped here."""
    refs = list(refs)[: cfg.nsweeps]
    if not refs:
        raise DataError(None, "no lidar file to aggregate", sample_token)
    key = refs[0]
    key_from_global = invert_transform(np.asarray(key.ego_to_global) @ np.asarray(key.sensor_to_ego))
    sensor = cfg.sensor if cfg.check_files else None
    # the compiled loop checks the columns in the pass that moves them; numpy checks on reading
    raws = [
        read_pcd_bin(ref.path, sample_token, cfg.point_columns, None if numba_switch.AVAILABLE else sensor)
        for ref in refs
    ]
    sizes = np.array([len(raw) for raw in raws], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)])
    points = np.empty((int(starts[-1]), 5), dtype=np.float32)  # filled in place: no per-file blocks to join
    lags, to_key = [], []
    for f, (ref, raw) in enumerate(zip(refs, raws)):
        key_from_sweep = key_from_global @ np.asarray(ref.ego_to_global) @ np.asarray(ref.sensor_to_ego)
        lag = (int(key.timestamp) - int(ref.timestamp)) * 1e-6
        block = points[starts[f] : starts[f + 1]]
        if numba_switch.AVAILABLE:
            bad = sweep_into(key_from_sweep, raw, block, cfg.intensity_scale, lag, sensor)
            if bad >= 0:  # the same message as the numpy check's, from the offending row
                check_columns(raw[bad : bad + 1], sensor, Path(ref.path), sample_token, first=bad)
        else:
            _transform_into(key_from_sweep, raw, block)
            block[:, 3] = raw[:, 3] if cfg.intensity_scale == 1.0 else raw[:, 3] * np.float32(cfg.intensity_scale)
            block[:, 4] = lag
        lags.append(lag)
        to_key.append(key_from_sweep)
    return AggregatedSweeps(
        sample_token=sample_token,
        points=points,
        source_file=np.repeat(np.arange(len(refs), dtype=np.int32), sizes),
        source_index=(np.arange(len(points), dtype=np.int64) - np.repeat(starts[:-1], sizes)).astype(np.int32),
        files=tuple(str(r.path) for r in refs),
        time_lags=np.asarray(lags, dtype=np.float64),
        sweep_to_keyframe=np.stack(to_key),
        lidar_to_ego=np.stack([np.asarray(r.sensor_to_ego, dtype=np.float64) for r in refs]),
    )


def _transform_into(T: np.ndarray, raw: np.ndarray, out: np.ndarray) -> None:
    """``out[:, :3] = apply_transform(T, raw)`` column by column, without the (N, 3) float64 temporary (the
    same float64 arithmetic, so the same float32 results)."""
    x, y, z = (raw[:, a].astype(np.float64) for a in range(3))
    for r in range(3):
        out[:, r] = T[r, 0] * x + T[r, 1] * y + T[r, 2] * z + T[r, 3]


def aggregate_sweeps(nusc: Any, sample_token: str, cfg: LidarConfig = LidarConfig()) -> AggregatedSweeps:
    """``aggregate_refs`` over the keyframe of ``sample_token`` and up to ``cfg.nsweeps - 1`` sweeps before
    it, following ``prev`` through the ``nusc.get`` tables (fewer at the start of a scene, as the devkit);
    ``nusc`` is a ``nuscenes.nuscenes.NuScenes``. ``files`` are the sample_data filenames."""
    try:
        sample = nusc.get("sample", sample_token)
    except KeyError:
        raise DataError(None, f"sample token {sample_token!r} is not in the sample table", sample_token) from None
    if LIDAR_CHANNEL not in sample["data"]:
        raise DataError(None, f"sample has no {LIDAR_CHANNEL} data", sample_token)
    records = [nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])]
    while records[-1]["prev"] and len(records) < cfg.nsweeps:
        records.append(nusc.get("sample_data", records[-1]["prev"]))
    refs = [
        LidarFileRef(
            os.path.join(nusc.dataroot, r["filename"]),
            int(r["timestamp"]),
            pose_matrix(nusc.get("calibrated_sensor", r["calibrated_sensor_token"])),
            pose_matrix(nusc.get("ego_pose", r["ego_pose_token"])),
        )
        for r in records
    ]
    return replace(aggregate_refs(refs, sample_token, cfg), files=tuple(r["filename"] for r in records))


@_jit
def _sweep_into(T, raw, out, scale, scaled, lag, check, intensity_max, beams):
    # the transform's entries in locals, and the columns' test apart from the copy: folded into one
    # flag without a branch per row, it costs a fifth of the early-exit loop, which then runs only to
    # find the first bad row of a file that has one
    t00, t01, t02, t03 = T[0, 0], T[0, 1], T[0, 2], T[0, 3]
    t10, t11, t12, t13 = T[1, 0], T[1, 1], T[1, 2], T[1, 3]
    t20, t21, t22, t23 = T[2, 0], T[2, 1], T[2, 2], T[2, 3]
    n = raw.shape[0]
    for i in range(n):
        x, y, z = np.float64(raw[i, 0]), np.float64(raw[i, 1]), np.float64(raw[i, 2])
        out[i, 0] = t00 * x + t01 * y + t02 * z + t03
        out[i, 1] = t10 * x + t11 * y + t12 * z + t13
        out[i, 2] = t20 * x + t21 * y + t22 * z + t23
        out[i, 3] = raw[i, 3] * scale if scaled else raw[i, 3]
        out[i, 4] = lag
    if not check:
        return -1
    ring_col = raw.shape[1] > 4
    ok = True
    for i in range(n):
        v = raw[i, 3]
        ok &= (v >= 0) & (v <= intensity_max)
    if ring_col:
        for i in range(n):
            g = raw[i, 4]
            ok &= (g >= 0) & (g < beams) & (g == math.floor(g))
    if ok:
        return -1
    for i in range(n):
        v = raw[i, 3]
        if not (v >= 0 and v <= intensity_max):
            return i
        if ring_col:
            g = raw[i, 4]
            if not (g >= 0 and g < beams and g == math.floor(g)):
                return i
    return -1


def sweep_into(T: np.ndarray, raw: np.ndarray, out: np.ndarray, intensity_scale: float, lag: float, sensor=None) -> int:
    """One sweep's rows of ``aggregate_refs``: ``out`` (N, 5) float32 gets x, y, z moved by the
    (4, 4) ``T`` (float64 arithmetic, as ``_transform_into``), the intensity ``raw[:, 3]`` (times
    ``intensity_scale`` in float32 unless it is 1) and the time lag. With a ``sensor``
    (``tacocc_prep.lidar.sensor.LidarSensor``), the same pass looks for the first row whose columns are not
    that sensor's (``sensor.check_columns``' test) and returns it, -1 when there is none."""
    check = sensor is not None
    return int(
        _sweep_into(
            np.ascontiguousarray(T, dtype=np.float64),
            raw,
            out,
            np.float32(intensity_scale),
            intensity_scale != 1.0,
            float(lag),
            check,
            np.float32(sensor.intensity_max if check else 0.0),
            np.float32(sensor.beams if check and sensor.ring_column else 0),
        )
    )
