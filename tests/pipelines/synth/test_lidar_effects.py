"""Where the synthetic lidar differs from a ray cast as a real one does: returns lost with range, on dark
and specular surfaces and at grazing angles; mirror ghosts below the road; clutter near the sensor. The
functions on hand-made rays, then the effects in the generated sweeps."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np

from tacocc.geometry import pose_matrix
from tacocc_prep.synth import lidar_effects as fx


def _rate(n=40000, seed=0, **kw) -> float:
    """The share of ``n`` identical rays that come back."""
    args = dict(t=20.0, albedo=(0.5, 0.5, 0.5), cos_inc=1.0, specular=False, foliage=False)
    args.update(kw)
    t = np.full(n, args["t"], float)
    albedo = np.tile(np.asarray(args["albedo"], float), (n, 1))
    return float(
        fx.detected(
            t,
            albedo,
            np.full(n, args["cos_inc"]),
            np.full(n, args["specular"]),
            np.full(n, args["foliage"]),
            np.random.default_rng(seed),
        ).mean()
    )


def test_returns_thin_out_with_range_darkness_grazing_and_on_paint():
    """Hand-worked: grey (reflectance 0.08 + 0.9 x 0.5 = 0.53) head on at 20 m has power 0.53, p =
    1 / (1 + (0.005 / 0.53)^2) = 0.9999; black asphalt (reflectance 0.17) grazed at cos 0.1 and 40 m
    has power 0.17 x 0.1 x 0.25 = 0.00425, p = 1 / (1 + (0.005 / 0.00425)^2) = 0.42; no hit never
    comes back."""
    sd = 3 * np.sqrt(0.25 / 40000)
    assert _rate() > 0.999
    assert abs(_rate(t=40.0, albedo=(0.1, 0.1, 0.1), cos_inc=0.1) - 0.42) < 0.01 + sd
    ranges = [_rate(t=t, albedo=(0.15, 0.15, 0.15), cos_inc=0.3) for t in (10.0, 30.0, 50.0, 70.0)]
    assert ranges == sorted(ranges, reverse=True) and ranges[0] > 0.99 > 0.6 > ranges[-1]
    albedos = [_rate(t=60.0, albedo=(a, a, a), cos_inc=0.3) for a in (0.05, 0.2, 0.5, 0.9)]
    assert albedos == sorted(albedos)
    grazing = [_rate(t=40.0, albedo=(0.2, 0.2, 0.2), cos_inc=c) for c in (1.0, 0.5, 0.2, 0.05)]
    assert grazing == sorted(grazing, reverse=True)
    # car paint and glass: most of the beam goes away, unless met head on
    assert _rate(t=60.0, cos_inc=0.5, specular=True) < _rate(t=60.0, cos_inc=0.5) - 0.1
    assert _rate(t=60.0, cos_inc=0.99, specular=True) > 0.99
    # leaves return well at the lidar's wavelength whatever their visible colour
    assert (
        _rate(t=60.0, albedo=(0.05, 0.15, 0.05), cos_inc=0.3, foliage=True)
        > _rate(t=60.0, albedo=(0.05, 0.15, 0.05), cos_inc=0.3) + 0.2
    )
    no_hit = fx.detected(
        np.full(5, np.inf),
        np.full((5, 3), 0.9),
        np.ones(5),
        np.zeros(5, bool),
        np.zeros(5, bool),
        np.random.default_rng(1),
    )
    assert not no_hit.any()


class _Wall:
    """A caster whose scene is one wall, the plane x = 30 (world frame)."""

    def cast(self, start, dirs, dynamic):
        start = np.broadcast_to(start, dirs.shape)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(dirs[:, 0] > 0, (30.0 - start[:, 0]) / dirs[:, 0], np.inf)
        return SimpleNamespace(t=t)


def test_mirror_ghost_lands_below_the_road_by_hand():
    """A beam from 1.8 m up, 5 degrees down, meets the road at t = 1.8 / sin 5 = 20.653 m (x = 20.574);
    it bounces up at 5 degrees and meets the wall x = 30 after (30 - 20.574) / cos 5 = 9.462 m: the
    sensor places the return at 30.115 m along the original beam, z = 1.8 - 30.115 sin 5 = -0.825,
    below the road. A beam whose bounce meets nothing is lost; a beam that hit no mirror never bounces."""
    origin = np.array([0.0, 0.0, 1.8])
    down = np.deg2rad(5.0)
    d = np.array(
        [[np.cos(down), 0.0, -np.sin(down)], [np.cos(down), 0.0, -np.sin(down)], [-np.cos(down), 0.0, -np.sin(down)]]
    )
    t = np.full(3, 1.8 / np.sin(down))
    normal = np.tile([0.0, 0.0, 1.0], (3, 1))
    mirror = np.array([True, False, True])
    rays, total = fx.mirror_ghosts(
        _Wall(), origin, d, t, normal, mirror, rate=1.0, dynamic=None, max_range=100.0, rng=np.random.default_rng(0)
    )
    assert rays.tolist() == [0, 2]
    assert abs(total[0] - 30.115) < 0.005
    assert (origin + d[0] * total[0])[2] < -0.8
    assert np.isinf(total[1])  # the bounce of the beam pointing away from the wall meets nothing


def test_clutter_lies_before_its_beams_surface_and_mostly_near_the_sensor():
    rng = np.random.default_rng(2)
    far = rng.uniform(2.0, 40.0, 20000)
    r = fx.clutter_ranges(far, rng)
    assert np.all(r >= 1.5) and np.all(r <= np.maximum(far, 1.6))
    assert np.mean(r < 6.0) > 0.6  # rain and dust crowd the first metres
    assert np.mean(r > 15.0) > 0.05  # some anywhere along the beam


def _sweeps(nusc, synth_dir: Path):
    """(points in the ego frame of their own sweep, hidden truth) of every lidar file of the fixture."""
    for sd in nusc.sample_data:
        if sd["channel"] != "LIDAR_TOP":
            continue
        pts = np.fromfile(synth_dir / "nuscenes" / sd["filename"], dtype=np.float32).reshape(-1, 5)
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        T = pose_matrix(cs)
        ego = pts[:, :3] @ T[:3, :3].T + T[:3, 3]
        truth = np.load(synth_dir / "ground_truth" / "lidar" / (Path(sd["filename"]).name + ".npy"))
        yield ego, truth


def test_generated_sweeps_carry_the_realistic_effects(nusc, synth_dir):
    """Every sweep's hidden truth names the effect of each injected return: mirror ghosts all below the
    road (the ego frame's z = 0), far below it as a rule; clutter mostly within a few metres; real
    returns never flagged with an effect."""
    ghosts, clutter = [], []
    for ego, truth in _sweeps(nusc, synth_dir):
        flags, effect = truth[:, 0], truth[:, 2]
        assert set(np.unique(effect)) <= {fx.EFFECT_NONE, fx.EFFECT_CLUTTER, fx.EFFECT_GHOST}
        assert np.all(flags[effect > 0] == 1) and np.all(effect[flags == 0] == fx.EFFECT_NONE)
        ghosts.append(ego[effect == fx.EFFECT_GHOST])
        rho = np.hypot(ego[:, 0], ego[:, 1])
        clutter.append(rho[effect == fx.EFFECT_CLUTTER])
    ghosts, clutter = np.concatenate(ghosts), np.concatenate(clutter)
    assert len(ghosts) >= 10 and len(clutter) >= 50
    assert np.all(ghosts[:, 2] < 0.0) and np.median(ghosts[:, 2]) < -0.5
    assert np.median(clutter) < 8.0
