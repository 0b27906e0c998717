"""What prep passes to the sky mask besides the image: the horizon from the calibration, the lidar returns
projected into the cameras (numba and numpy alike), the earlier sweeps' returns the keyframe sees through,
and day or night from a keyframe's cameras together."""

from __future__ import annotations

import numpy as np
import pytest

from tacocc.errors import DataError
from tacocc.geometry import invert_transform
from tacocc_prep import sky_kernels
from tacocc_prep.lidar import compiled as numba_switch
from tacocc_prep.lidar.sensor import hdl32e
from tacocc_prep.sky import exposure, keyframe_exposure, sky_mask, sky_masks
from tacocc_prep.sky_evidence import (
    HORIZON_MARGIN_DEG,
    SEEN_THROUGH_MARGIN_FRAC,
    SEEN_THROUGH_MARGIN_M,
    _bins_numpy,
    direction_bins,
    horizon_rows,
    prep_evidence,
    seen_through,
    sky_pixels_numpy,
    sky_usable_numpy,
)

CAM_AXES = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # camera (x right, y down, z fwd) -> ego


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def _camera_to_ego(yaw=0.0, pitch=0.0, roll=0.0, height=1.5) -> np.ndarray:
    """A camera turned by yaw about the ego z axis, pitched down by ``pitch`` and rolled by ``roll``."""
    T = np.eye(4)
    T[:3, :3] = _rot("z", yaw) @ _rot("y", pitch) @ _rot("x", roll) @ CAM_AXES
    T[:3, 3] = (1.0, 0.0, height)
    return T


def _brute_horizon(K, cam_to_ego, w, h, margin):
    """Per column, the last row whose pixel-centre ray points at most ``margin`` below the horizontal,
    found by walking every row (the elevation of a column's rays falls monotonically down the image
    for these cameras); -1 when no row does, h when all do."""
    R = cam_to_ego[:3, :3]
    out = np.empty(w)
    for u in range(w):
        d = (
            np.stack(
                [np.full(h, (u + 0.5 - K[0, 2]) / K[0, 0]), (np.arange(h) + 0.5 - K[1, 2]) / K[1, 1], np.ones(h)], 1
            )
            @ R.T
        )
        ok = np.degrees(np.arcsin(d[:, 2] / np.linalg.norm(d, axis=1))) >= -margin
        out[u] = h if ok.all() else (np.flatnonzero(ok).max() if ok.any() else -1)
    return out


@pytest.mark.parametrize(
    "pose",
    [
        dict(),
        dict(pitch=4.0),
        dict(pitch=-6.0),
        dict(roll=8.0),
        dict(yaw=90.0, pitch=2.0),
        dict(pitch=40.0),
        dict(pitch=-60.0),
    ],
)
def test_horizon_rows_equal_a_walk_down_every_column(pose):
    w, h = 160, 90
    K = np.array([[120.0, 0, 81.3], [0, 120.0, 44.7], [0, 0, 1]])
    T = _camera_to_ego(**pose)
    rows = horizon_rows(K, T, w, h)
    np.testing.assert_array_equal(rows, _brute_horizon(K, T, w, h, HORIZON_MARGIN_DEG))


def test_horizon_rows_refuse_a_skewed_matrix():
    with pytest.raises(DataError, match="pinhole"):
        horizon_rows(np.array([[100.0, 3.0, 50], [0, 100, 40], [0, 0, 1]]), np.eye(4), 100, 80)


def _rig(n=3, w=200, h=120):
    """n cameras around a lidar 1.8 m above the road (ego z = 0 on the road)."""
    lidar_to_ego = np.eye(4)
    lidar_to_ego[:3, 3] = (0.9, 0.0, 1.8)
    Ks, l2c = [], []
    for c in range(n):
        K = np.array([[150.0, 0, w / 2], [0, 150.0, h / 2], [0, 0, 1]])
        cam_to_ego = _camera_to_ego(yaw=120.0 * c, pitch=1.0, height=1.5)
        Ks.append(K)
        l2c.append(invert_transform(cam_to_ego) @ lidar_to_ego)
    return Ks, l2c, lidar_to_ego


def _cloud(rng, n=20000):
    pts = rng.uniform(-40, 40, (n, 3))
    pts[:, 2] = rng.uniform(-3, 12, n)
    return pts.astype(np.float32)


def test_lidar_pixels_numba_and_numpy_alike_and_equal_to_projecting_each_point():
    """Both paths give the same pixels; and they are every point the lowest camera may see above its
    horizon (the relevance test, worked here in float64 on its own) projected with K [R|t] and kept
    inside the image and 0.5 m in front of the camera."""
    rng = np.random.default_rng(0)
    pts = _cloud(rng)
    Ks, l2c, l2e = _rig()
    w, h = 200, 120
    ev_np = prep_evidence(pts, Ks, l2c, l2e, 0.0, w, h, compiled=False)
    if numba_switch.AVAILABLE:
        ev_nb = prep_evidence(pts, Ks, l2c, l2e, 0.0, w, h, compiled=True)
        for (h1, p1, m1), (h2, p2, m2) in zip(ev_np, ev_nb):
            np.testing.assert_array_equal(h1, h2)
            np.testing.assert_array_equal(p1, p2)
            assert m1 is None and m2 is None  # no misses without the keyframe's sweep and its sensor
    e = pts.astype(np.float64) @ l2e[:3, :3].T + l2e[:3, 3]
    slope = np.tan(np.deg2rad(HORIZON_MARGIN_DEG + 1.0))
    relevant = e[:, 2] >= (1.5 - 0.3) - slope * np.hypot(e[:, 0], e[:, 1])
    for (_, pixels, _), K, T in zip(ev_np, Ks, l2c):
        cam = pts[relevant].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        uvw = cam @ K.T
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        ok = (cam[:, 2] >= 0.5) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        assert len(pixels) == ok.sum() > 100
        np.testing.assert_allclose(pixels, np.stack([u[ok], v[ok]], 1), atol=1e-3)


def test_sky_pixels_twin_on_float64_points_and_no_camera():
    rng = np.random.default_rng(1)
    pts = _cloud(rng, 3000).astype(np.float64)
    Ks, l2c, l2e = _rig(2)
    mats = np.stack([K @ T[:3, :4] for K, T in zip(Ks, l2c)])
    out_np = sky_pixels_numpy(pts, l2e[:3], 0.0, 1.2, 0.07, mats, 0.5, 200, 120)
    if numba_switch.AVAILABLE:
        out_nb = sky_kernels.sky_pixels(pts, l2e[:3], 0.0, 1.2, 0.07, mats, 0.5, 200, 120)
        for a, b in zip(out_np, out_nb):
            np.testing.assert_array_equal(a, b)
        rows = rng.permutation(len(pts))[:1000]  # some rows, read in place and in their order
        in_place = sky_kernels.sky_pixels(pts, l2e[:3], 0.0, 1.2, 0.07, mats, 0.5, 200, 120, rows=rows)
        taken = sky_pixels_numpy(pts[rows], l2e[:3], 0.0, 1.2, 0.07, mats, 0.5, 200, 120)
        assert sum(len(a) for a in taken) > 50
        for a, b in zip(taken, in_place):
            np.testing.assert_array_equal(a, b)
    assert prep_evidence(pts, [], [], l2e, 0.0, 200, 120) == []


def _spherical(r, az_deg, el_deg):
    r, az, el = np.broadcast_arrays(np.float64(r), np.deg2rad(az_deg), np.deg2rad(el_deg))
    return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], -1)


def test_seen_through_by_hand():
    """The keyframe sweep sees a wall 20 m away all around on the beam at 0 degrees (and nothing on the
    beam at +5.3: the open sky). Earlier returns: a vehicle 6 m away that has moved on (seen through);
    the same wall at 20.5 m (within 1 m + 5%: kept); a return on the empty beam (seen through: the
    keyframe's beam passed there); one above the top beam and one below the bottom one (nothing known:
    kept); and the keyframe's own returns are never seen through."""
    sensor = hdl32e()
    az = np.arange(0, 360, 0.2)
    wall = _spherical(20.0, az, 0.0)
    earlier = np.stack(
        [
            _spherical(6.0, 30.0, 0.0),
            _spherical(20.5, 30.0, 0.0),
            _spherical(15.0, 60.0, 5.3),
            _spherical(10.0, 90.0, 14.0),
            _spherical(10.0, 90.0, -35.0),
        ]
    )
    pts = np.concatenate([wall, earlier])
    from_keyframe = np.r_[np.ones(len(wall), bool), np.zeros(len(earlier), bool)]
    out = seen_through(pts, from_keyframe, sensor)
    assert not out[: len(wall)].any()
    assert out[len(wall) :].tolist() == [True, False, True, False, False]
    assert not seen_through(pts, np.ones(len(pts), bool), sensor).any()  # one sweep: nothing to check


def test_direction_bins_by_hand_and_on_their_bounds():
    """A beam's elevation falls in its own bin (bins centred on the beams), azimuth bins are two firings
    wide from -180 degrees; a direction on an azimuth bound is decided by the bound's side (the same
    way by the kernel and its twin whatever atan2's last bit says: the next test)."""
    from tacocc_prep.sky_evidence import _bins_numpy

    sensor = hdl32e()
    el_bounds, az_cos, az_sin = direction_bins(sensor)
    assert len(el_bounds) == 33 and len(az_cos) == int(round(360 / (2 * 0.33)))
    n_az = len(az_cos)
    el = sensor.elevation_min_deg + np.array([0, 7, 31]) * np.rad2deg(sensor.beam_step_rad)
    p = _spherical(10.0, np.array([-179.9, 0.1, 179.9]), el)
    e, a, _ = _bins_numpy(p[:, 0], p[:, 1], p[:, 2], el_bounds, az_cos, az_sin)
    assert e.tolist() == [0, 7, 31]
    assert a.tolist() == [0, n_az // 2, n_az - 1]
    above = _spherical(10.0, 0.0, sensor.elevation_max_deg + 1.0)[None]
    assert _bins_numpy(above[:, 0], above[:, 1], above[:, 2], el_bounds, az_cos, az_sin)[0].tolist() == [-1]
    on_bound = np.stack([az_cos * 20.0, az_sin * 20.0, np.zeros(n_az)], 1)  # every azimuth bound itself
    _, a, _ = _bins_numpy(on_bound[:, 0], on_bound[:, 1], on_bound[:, 2], el_bounds, az_cos, az_sin)
    # on a bound (to rounding), a direction lies in the bin it opens or the one it closes, never further
    assert set(((a - np.arange(n_az)) % n_az).tolist()) <= {0, n_az - 1}


def test_sky_usable_numba_and_numpy_alike():
    """The returns the sky mask may use, by the kernel and by its twin, on a cloud of 10 sweeps whose
    earlier ones hold a vehicle that moved, and directions placed on the bins' bounds."""
    rng = np.random.default_rng(3)
    sensor = hdl32e()
    pts = _cloud(rng, 30000).astype(np.float64)
    el_bounds, az_cos, az_sin = direction_bins(sensor)
    on = rng.integers(0, len(az_cos), 2000)
    pts[:2000, 0], pts[:2000, 1] = az_cos[on] * 25.0, az_sin[on] * 25.0  # on the azimuth bounds
    up = rng.integers(0, len(el_bounds), 2000)  # and on the elevation bounds (sin(elevation) = the bound)
    rho = 30.0 * np.sqrt(1.0 - el_bounds[up] ** 2)
    theta = rng.uniform(-np.pi, np.pi, 2000)
    pts[2000:4000, :3] = np.stack([rho * np.cos(theta), rho * np.sin(theta), 30.0 * el_bounds[up]], 1)
    from_keyframe = rng.random(len(pts)) < 0.1
    surfaces = rng.random(len(pts)) < 0.95
    Ks, l2c, l2e = _rig()
    args = (
        pts.astype(np.float32),
        surfaces,
        from_keyframe,
        l2e[:3],
        0.0,
        1.2,
        0.07,
        el_bounds,
        az_cos,
        az_sin,
        SEEN_THROUGH_MARGIN_FRAC,
        SEEN_THROUGH_MARGIN_M,
    )
    for check in (True, False):
        ref, ref_range = sky_usable_numpy(*args, check)
        if numba_switch.AVAILABLE:
            use, nearest = sky_kernels.sky_usable(*args, check)
            np.testing.assert_array_equal(use, ref)
            np.testing.assert_array_equal(nearest, ref_range)
    ref, nearest = sky_usable_numpy(*args, True)
    relevant, nearest_unchecked = sky_usable_numpy(*args, False)
    # the range image holds the keyframe's surface returns whichever way: a slow count bin by bin
    e, a, r = _bins_numpy(*args[0][from_keyframe & surfaces].astype(np.float64).T, el_bounds, az_cos, az_sin)
    slow = np.full(nearest.shape, np.inf)
    for ei, ai, ri in zip(e, a, r):
        if ei >= 0:
            slow[ei, ai] = min(slow[ei, ai], ri)
    np.testing.assert_array_equal(nearest, slow)
    np.testing.assert_array_equal(nearest_unchecked, slow)
    assert relevant[~surfaces].sum() == 0 and (relevant & ~ref).sum() > 100  # some are seen through ...
    assert (
        not (ref & ~relevant).any() and (ref[from_keyframe] == relevant[from_keyframe]).all()
    )  # ... none of the keyframe's
    px_np = prep_evidence(
        pts, Ks, l2c, l2e, 0.0, 200, 120, compiled=False, surfaces=surfaces, from_keyframe=from_keyframe, sensor=sensor
    )
    if numba_switch.AVAILABLE:
        px_nb = prep_evidence(
            pts,
            Ks,
            l2c,
            l2e,
            0.0,
            200,
            120,
            compiled=True,
            surfaces=surfaces,
            from_keyframe=from_keyframe,
            sensor=sensor,
        )
        for (h1, p1, m1), (h2, p2, m2) in zip(px_np, px_nb):
            np.testing.assert_array_equal(h1, h2)
            np.testing.assert_array_equal(p1, p2)
            np.testing.assert_array_equal(m1, m2)


def test_prep_evidence_leaves_out_what_the_keyframe_sees_through():
    """A vehicle's returns from an earlier sweep, 4 m ahead and 2.5 m up, project into the front camera;
    the keyframe sweep sees a wall 30 m away through them: with ``from_keyframe`` they are left out."""
    sensor = hdl32e()
    Ks, l2c, l2e = _rig(1)
    az = np.arange(-60, 60, 0.25)
    wall = np.concatenate([_spherical(30.0, az, el) for el in (2.0, 4.67, 7.33)])
    ghost = _spherical(4.0, np.arange(-10, 10, 0.5), 9.0)
    pts = np.concatenate([wall, ghost]).astype(np.float32)
    kf = np.r_[np.ones(len(wall), bool), np.zeros(len(ghost), bool)]
    all_px = prep_evidence(pts, Ks, l2c, l2e, 0.0, 200, 120)[0][1]
    kept_px = prep_evidence(pts, Ks, l2c, l2e, 0.0, 200, 120, from_keyframe=kf, sensor=sensor)[0][1]
    wall_px = prep_evidence(pts[kf], Ks, l2c, l2e, 0.0, 200, 120)[0][1]
    assert len(all_px) > len(wall_px) > 0
    np.testing.assert_array_equal(kept_px, wall_px)


def test_exposure_classes_of_the_whole_image():
    day = np.full((10, 10), 60.0)
    night = np.full((10, 10), 12.0)
    night[:1] = 45.0  # a few lit windows: the bright end stays below 48
    dim = np.full((10, 10), 35.0)
    dim[:2] = 55.0  # overcast dusk: median 35, bright end 55
    canopy_day = np.full((10, 10), 20.0)
    canopy_day[:3] = 90.0  # a dark canopy filling most of a sunny frame: the bright end says day
    assert [exposure(x) for x in (day, night, dim, canopy_day)] == ["day", "night", "dim", "day"]


def _scene(l_sky: float, l_ground: float, h=90, w=160, lit=None):
    img = np.zeros((h, w, 3), np.uint8)
    img[: h // 3] = l_sky
    rng = np.random.default_rng(int(l_sky))
    img[h // 3 :] = np.clip(l_ground + rng.normal(0, 25, (h - h // 3, w, 1)), 0, 255)
    if lit is not None:
        img[lit] = 235  # a wall in the headlights
    return img


def test_keyframe_exposure_takes_the_cameras_together():
    """One camera of a night keyframe sees a wall in the headlights: alone it reads as day; with the
    other five, the keyframe is night, and ``sky_masks`` masks every camera as ``sky_mask`` does with
    that class."""
    night = [_scene(18, 25) for _ in range(5)]
    lit = _scene(18, 25, lit=(slice(40, 70), slice(0, 30)))  # 6% of its image, 1% of the keyframe
    assert exposure(np.asarray(lit, np.float32).mean(-1) * (100 / 255)) == "day"
    images = night + [lit]
    kind = keyframe_exposure(images)
    assert kind == "night"
    masks = sky_masks(images)
    for im, m in zip(images, masks):
        np.testing.assert_array_equal(m, sky_mask(im, exposure_class=kind))
    assert sky_masks([]) == []
    with pytest.raises(DataError, match="2 images but 1 horizons"):
        sky_masks(images[:2], horizon_rows=[None])


def test_missed_directions_by_hand():
    """An HDL-32E range image (lidar 1.8 m above the road) with four kinds of azimuth column:
    a roof 20 m away whose top return is beam 23 (0 degrees, 1.8 m up) under 8 empty beams, nine
    columns wide; the road, whose top return is beam 20 (-4 degrees at 25 m: 0.06 m up); a facade
    65 m away, beyond the 70 m range less 10 m; and a lone empty bin among returns. Only the roof's
    beams 24..31 count, in the columns whose two neighbours on either side are empty too (the middle 5)."""
    from tacocc_prep.sky_evidence import miss_directions

    sensor = hdl32e()
    n_el = sensor.beams
    el_bounds, az_cos, _ = direction_bins(sensor)
    n_az = len(az_cos)
    nearest = np.full((n_el, n_az), 10.0)  # every bin a return 10 m away (a wall all round) ...
    roof, road, far, lone = range(100, 109), range(200, 209), range(300, 309), 400
    for cols, top, r in ((roof, 23, 20.0), (road, 20, 25.0), (far, 26, 65.0)):
        nearest[:, cols] = np.inf
        nearest[: top + 1, cols] = r
    nearest[28, lone] = np.inf
    to_ego = np.eye(4)
    to_ego[2, 3] = 1.8
    dirs = miss_directions(nearest, sensor, to_ego, ground_z=0.0)
    el = np.deg2rad(sensor.elevation_min_deg) + np.arange(n_el) * sensor.beam_step_rad
    theta = -np.pi + (np.arange(n_az) + 0.5) * (2 * np.pi / n_az)
    expected = [
        (np.cos(el[e]) * np.cos(theta[k]), np.cos(el[e]) * np.sin(theta[k]), np.sin(el[e]))
        for e in range(24, 32)
        for k in range(102, 107)
    ]
    np.testing.assert_allclose(dirs, np.array(expected), atol=1e-12)
    # without the lidar's pose nothing says where the road is: the road's misses at or above -0.5 degrees
    # (beams 23..31) and the facade's (27..31) count too
    assert len(miss_directions(nearest, sensor)) == 5 * (8 + 9 + 5)


def test_prep_evidence_gives_the_missed_directions_above_a_roofline():
    """The keyframe's beams hit a 4 m wall 20 m ahead up to beam 5.34 degrees and miss above it: the
    misses project into the front camera above the wall's top returns, column by column; without the
    keyframe's flags there are none."""
    sensor = hdl32e()
    Ks, l2c, l2e = _rig(1)
    el_bounds, az_cos, _ = direction_bins(sensor)
    step = 360.0 / len(az_cos)
    az = np.arange(-60, 60, step) + step / 2
    beams = sensor.elevation_min_deg + np.arange(sensor.beams) * np.rad2deg(sensor.beam_step_rad)
    wall = np.concatenate([_spherical(20.0 / np.cos(np.deg2rad(e)), az, e) for e in beams if -1 < e < 5.4])
    road = np.concatenate([_spherical(1.8 / np.sin(np.deg2rad(-e)), az, e) for e in beams if e < -5])
    pts = np.concatenate([wall, road]).astype(np.float32)
    ev = prep_evidence(pts, Ks, l2c, l2e, 0.0, 200, 120, from_keyframe=np.ones(len(pts), bool), sensor=sensor)[0]
    assert ev.miss_pixels is not None and len(ev.miss_pixels) > 100
    top = {}
    for u, v in ev.lidar_pixels:
        top[int(u)] = min(top.get(int(u), 1e9), v)
    under = [v < top[int(u)] - 1.0 for u, v in ev.miss_pixels if int(u) in top]
    assert len(under) > 100 and all(under)
    assert prep_evidence(pts, Ks, l2c, l2e, 0.0, 200, 120)[0].miss_pixels is None


def test_a_rigs_horizon_is_worked_out_once_and_handed_out_as_a_copy():
    from tacocc_prep import sky_evidence

    Ks, l2c, l2e = _rig()
    T = np.asarray(l2e, np.float64) @ np.linalg.inv(np.asarray(l2c[0], np.float64))
    sky_evidence._horizon_of.cache_clear()
    first = sky_evidence._rig_horizon(Ks[0], T, 200, 120, 3.0)
    np.testing.assert_array_equal(first, horizon_rows(Ks[0], T, 200, 120, 3.0))
    first[:] = -7.0  # the caller's copy: the cached rows stay as they were
    again = sky_evidence._rig_horizon(Ks[0], T, 200, 120, 3.0)
    np.testing.assert_array_equal(again, horizon_rows(Ks[0], T, 200, 120, 3.0))
    assert sky_evidence._horizon_of.cache_info().hits == 1


@pytest.mark.parametrize("with_pose", [True, False])
def test_missed_runs_numba_and_numpy_alike(with_pose):
    """The compiled loop against its numpy twin on range images with every kind of column: empty runs
    across the azimuth wrap, returns near and at the range limit, NaN bins, a tilted lidar."""
    from tacocc.geometry import make_transform
    from tacocc_prep.sky_evidence import MISS_RANGE_BEHIND_M, missed_runs_numpy

    sensor = hdl32e()
    n_el = sensor.beams
    _, az_cos, _ = direction_bins(sensor)
    n_az = len(az_cos)
    el = np.deg2rad(sensor.elevation_min_deg) + np.arange(n_el) * sensor.beam_step_rad
    theta = -np.pi + (np.arange(n_az) + 0.5) * (2 * np.pi / n_az)
    rng = np.random.default_rng(4)
    tilt = np.linalg.qr(np.eye(3) + 0.05 * rng.normal(size=(3, 3)))[0]
    to_ego = make_transform(tilt * np.sign(np.linalg.det(tilt)), (0.9, 0.0, 1.8)) if with_pose else None
    for trial in range(6):
        nearest = rng.uniform(1.0, 75.0, (n_el, n_az))
        nearest[rng.random((n_el, n_az)) < 0.3 + 0.1 * trial] = np.inf
        nearest[:, :4] = np.inf  # a run across the wrap (the last bins are its neighbours)
        nearest[:, -3:] = np.inf
        nearest[rng.random((n_el, n_az)) < 0.01] = np.nan
        args = (nearest, el, theta, to_ego, 0.0, np.deg2rad(-0.5), sensor.max_range_m - MISS_RANGE_BEHIND_M)
        want = missed_runs_numpy(*args)
        got = sky_kernels.missed_runs(*args)
        assert want.any() and not want.all()
        np.testing.assert_array_equal(got, want)
