"""Sky masks: hand-made images whose sky is known by construction, and the synthetic world's ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from tacocc.errors import DataError
from tacocc_prep.sky import SkyMaskConfig, sky_mask


def _sky_gradient(h: int, w: int, top: tuple, bottom: tuple) -> np.ndarray:
    t = np.linspace(0.0, 1.0, h)[:, None, None]
    column = (1 - t) * np.asarray(top, float) + t * np.asarray(bottom, float)
    return np.broadcast_to(column, (h, w, 3)).copy()


def _texture(rng: np.random.Generator, h: int, w: int, base: float, amplitude: float, block: int) -> np.ndarray:
    """Gray-ish blocks of random brightness: gravel, a facade, foliage seen from afar."""
    cells = rng.uniform(-amplitude, amplitude, (h // block + 1, w // block + 1))
    blocks = np.kron(cells, np.ones((block, block)))[:h, :w]
    tint = rng.uniform(-8, 8, 3)
    return base + blocks[..., None] + tint


def _u8(img: np.ndarray, rng: np.random.Generator, noise: float) -> np.ndarray:
    return np.clip(img + rng.normal(0.0, noise, img.shape), 0, 255).astype(np.uint8)


def _jpeg(img: np.ndarray, quality: int = 85) -> np.ndarray:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum()) / max(float((a | b).sum()), 1.0)


# --- hand-made images ------------------------------------------------------------------------------


def test_smooth_bright_band_over_texture_is_the_band():
    rng = np.random.default_rng(0)
    h, w, band = 120, 200, 40
    img = _texture(rng, h, w, base=105, amplitude=40, block=2)
    img[:band] = _sky_gradient(band, w, (105, 150, 235), (185, 205, 240))
    mask = sky_mask(_u8(img, rng, 1.5))
    assert mask.shape == (h, w) and mask.dtype == bool
    assert mask[: band - 2].all()  # the band, but for its last two rows ...
    assert not mask[band + 2 :].any()  # ... and nothing two rows below it
    assert abs(int(mask.sum()) - band * w) <= 2 * w


def test_texture_everywhere_has_no_sky():
    rng = np.random.default_rng(1)
    img = _texture(rng, 150, 240, base=140, amplitude=45, block=2)
    assert not sky_mask(_u8(img, rng, 2.0)).any()


def test_bright_smooth_region_away_from_the_top_border_is_not_sky():
    rng = np.random.default_rng(2)
    img = _texture(rng, 150, 240, base=90, amplitude=40, block=2)
    img[30:90, 40:200] = _sky_gradient(60, 160, (140, 180, 245), (200, 215, 245))  # a sky-like billboard
    assert not sky_mask(_u8(img, rng, 1.5)).any()


def test_smooth_wall_filling_the_frame_is_not_sky():
    rng = np.random.default_rng(3)
    img = np.full((180, 320, 3), (200, 190, 175), float)  # a plain wall in front of the camera
    assert not sky_mask(_u8(img, rng, 1.5)).any()


def _skyline(rng: np.random.Generator, h: int = 225, w: int = 400) -> tuple:
    """A street photo in miniature: a sky gradient, buildings with window grids, a pole, a road.
    Returns (image, true sky mask)."""
    img = _sky_gradient(h, w, (95, 140, 225), (200, 215, 235))
    sky = np.ones((h, w), bool)
    x = 0
    while x < w:
        bw = int(rng.integers(40, 90))
        roof = int(rng.integers(25, 110))
        facade = _texture(rng, h - roof, min(bw, w - x), base=float(rng.uniform(90, 170)), amplitude=12, block=3)
        facade[(np.arange(h - roof) % 14 < 7)[:, None] & (np.arange(facade.shape[1]) % 12 < 6)[None, :]] *= 0.55
        img[roof:, x : x + bw] = facade
        sky[roof:, x : x + bw] = False
        x += bw + int(rng.integers(0, 40))  # gaps between buildings show sky down to the horizon
    horizon = 130
    img[horizon:] = _texture(rng, h - horizon, w, base=85, amplitude=25, block=2)  # the road
    sky[horizon:] = False
    img[15:, 250:253] = (70, 70, 75)  # a pole reaching into the sky
    sky[15:, 250:253] = False
    return _jpeg(_u8(img, rng, 2.0)), sky


@pytest.mark.parametrize("seed", [4, 5, 6])
def test_skyline_photo_mask_matches_the_silhouette(seed):
    """Measured: IoU 0.958..0.974 and not one false sky pixel; what is missed are slits between
    buildings a few pixels wide, below the working resolution."""
    img, truth = _skyline(np.random.default_rng(seed))
    mask = sky_mask(img)
    assert _iou(mask, truth) >= 0.94
    assert not mask[2 * img.shape[0] // 3 :].any()
    assert (mask & ~truth).sum() <= 0.002 * truth.sum()  # errs towards "not sky"


def test_large_image_refined_in_two_steps_as_in_one():
    """A 1280x720 skyline (8 working widths): the band re-decided at half size and then near that
    level's boundary at full size gives the mask that re-deciding the whole band at full size gives
    (to a few pixels along the boundary), and both match the silhouette."""
    small, truth_small = _skyline(np.random.default_rng(4))
    img = cv2.resize(small, (1280, 720), interpolation=cv2.INTER_CUBIC)
    truth = cv2.resize(truth_small.astype(np.uint8), (1280, 720), interpolation=cv2.INTER_NEAREST) > 0
    two = sky_mask(img)  # refine_steps=4: 1280 >= 2 * 4 * 160
    one = sky_mask(img, SkyMaskConfig(refine_steps=1))
    assert _iou(one, truth) >= 0.94 and _iou(two, truth) >= 0.94
    assert (one != two).sum() <= 0.002 * truth.size
    assert (two & ~truth).sum() <= 0.003 * truth.sum()


def test_channel_reversed_view_is_accepted():
    img, _ = _skyline(np.random.default_rng(4))
    bgr = np.ascontiguousarray(img[..., ::-1])
    assert np.array_equal(sky_mask(bgr[..., ::-1]), sky_mask(img))


def test_dark_noisy_night_sky_over_lit_street():
    rng = np.random.default_rng(7)
    h, w, band = 180, 320, 60
    img = _texture(rng, h, w, base=95, amplitude=25, block=3)  # walls and road lit by street lights
    img[:band] = _sky_gradient(band, w, (12, 15, 32), (24, 28, 48))
    mask = sky_mask(_u8(img, rng, 5.0))  # night: heavy sensor noise
    truth = np.zeros((h, w), bool)
    truth[:band] = True
    assert _iou(mask, truth) >= 0.9
    assert not mask[band + 3 :].any()


def test_image_smaller_than_the_working_width_and_odd_sizes():
    rng = np.random.default_rng(8)
    for h, w in [(60, 100), (187, 333)]:
        band = h // 3
        img = _texture(rng, h, w, base=100, amplitude=40, block=2)
        img[:band] = _sky_gradient(band, w, (110, 155, 235), (180, 200, 240))
        mask = sky_mask(_u8(img, rng, 1.5))
        assert mask.shape == (h, w)
        truth = np.zeros((h, w), bool)
        truth[:band] = True
        assert _iou(mask, truth) >= 0.9


def test_config_is_honoured():
    rng = np.random.default_rng(9)
    img = _texture(rng, 120, 200, base=105, amplitude=40, block=2)
    img[:40] = _sky_gradient(40, 200, (105, 150, 235), (185, 205, 240))
    img = _u8(img, rng, 1.5)
    assert sky_mask(img).any()
    # a seed must cover more than the band's share of the image: nothing qualifies
    assert not sky_mask(img, SkyMaskConfig(min_seed_frac=0.5)).any()


@pytest.mark.parametrize(
    "bad, what",
    [
        (np.zeros((40, 60, 3), np.float32), "dtype"),
        (np.zeros((40, 60), np.uint8), "shape"),
        (np.zeros((40, 60, 4), np.uint8), "shape"),
        (np.zeros((4, 60, 3), np.uint8), "too small"),
        ([[0, 0, 0]], "numpy array"),
    ],
)
def test_bad_input_is_a_one_line_error_naming_the_argument(bad, what):
    with pytest.raises(DataError) as err:
        sky_mask(bad, source="cam/x.jpg")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("cam/x.jpg: image_rgb") and what in msg


# --- the synthetic world's ground truth ------------------------------------------------------------


def _synth_keyframes(root: Path):
    """Per keyframe of a `tacocc-prep synth` run: its scene's lighting, its camera images (RGB), their true
    sky masks and what prep passes to ``sky_masks`` (the horizon, the returns of its sweeps as prep
    keeps them), computed by prep's own functions."""
    from tacocc_prep.cameras import ImageGeometry, camera_matrices, read_image
    from tacocc_prep.lidar import aggregate_refs, denoise
    from tacocc_prep.nuscenes_reader import build_tasks, open_nuscenes, read_splits
    from tacocc_prep.prep_config import tiny
    from tacocc_prep.sky_evidence import prep_evidence

    dataroot = root / "nuscenes"
    nusc = open_nuscenes(dataroot, "v1.0-trainval")
    lidar = tiny().lidar
    lighting = {s["name"]: s["lighting"] for s in json.loads((root / "ground_truth" / "scenes.json").read_text())}
    for task in build_tasks(nusc, read_splits(dataroot, "v1.0-trainval"), None, root / "occupancy", lidar.nsweeps):
        agg = aggregate_refs(task.sweeps, task.token, lidar)
        seen = denoise(agg, lidar).surface_returns
        images = [np.ascontiguousarray(read_image(cam.path, task.token)) for cam in task.cameras]
        H, W = images[0].shape[:2]
        mats = [camera_matrices(cam, task.keyframe, ImageGeometry(1.0, 0), (W, H)) for cam in task.cameras]
        evidence = prep_evidence(
            agg.points,
            [m[0] for m in mats],
            [m[1] for m in mats],
            task.keyframe.sensor_to_ego,
            lidar.ground_z,
            W,
            H,
            surfaces=seen,
            from_keyframe=agg.source_file == 0,
            sensor=lidar.sensor,
        )
        truths = [
            cv2.imread(
                str(root / "ground_truth" / "cameras" / cam.channel / f"{Path(cam.path).stem}_class.png"),
                cv2.IMREAD_UNCHANGED,
            )
            == 255
            for cam in task.cameras
        ]
        yield lighting[task.scene_name], images, truths, evidence


def test_synthetic_world_day_and_dusk_iou(synth_dir):
    """This fixture (320x180, seed 7) has an overexposed day sky beside white walls and a grey overcast
    dusk. Measured with prep's evidence: pooled IoU 0.81 day (precision 0.92: the sunlit walls behind
    trees that the lidar does not reach look like the sky), 0.95 dusk (precision 0.997); from the image
    alone 0.64 and 0.79, so the evidence is what holds the day. The bounds leave room for renderer
    changes, not for a method that stops working."""
    from tacocc_prep.sky import sky_masks

    counts = {}
    for lighting, images, truths, evidence in _synth_keyframes(synth_dir):
        masks = sky_masks(
            images,
            horizon_rows=[e.horizon_rows for e in evidence],
            lidar_pixels=[e.lidar_pixels for e in evidence],
            lidar_misses=[e.miss_pixels for e in evidence],
        )
        alone = sky_masks(images)
        c = counts.setdefault(lighting, np.zeros(7))
        for mask, image_only, truth in zip(masks, alone, truths):
            c += [
                (mask & truth).sum(),
                (mask | truth).sum(),
                mask.sum(),
                truth.sum(),
                truth.size,
                (image_only & truth).sum(),
                (image_only | truth).sum(),
            ]
    assert set(counts) == {"day", "dusk"}
    for lighting, bound, precision in [("day", 0.75, 0.88), ("dusk", 0.90, 0.98)]:
        inter, union, predicted, actual, pixels, _, _ = counts[lighting]
        assert actual >= 0.05 * pixels  # the fixture shows enough sky for the bound to mean something
        assert inter / union >= bound, lighting
        assert inter / predicted >= precision, lighting  # sky hardly spills onto walls, never the street
    inter, union, _, _, _, inter_alone, union_alone = counts["day"]
    assert inter / union >= inter_alone / union_alone + 0.1  # the horizon and the lidar matter


@pytest.mark.parametrize("shape", [(90, 160, 3), (3000, 3), (7, 3)])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_three_channel_sums_are_numpys_reductions_bit_for_bit(shape, dtype):
    from tacocc_prep.sky_measures import norm3 as _norm3
    from tacocc_prep.sky_measures import sum3 as _sum3

    x = (np.random.default_rng(3).standard_normal(shape) * 37).astype(dtype)
    assert np.array_equal(_sum3(x), x.sum(-1))
    assert np.array_equal(_norm3(x), np.linalg.norm(x, axis=-1))


# --- what prep knows besides the image: the horizon and the lidar -----------------------------------


def _level_camera(h: int, w: int, f: float, cy: float):
    """K and camera -> ego of a level forward camera (x right, y down, z forward -> x forward, y left, z up)."""
    K = np.array([[f, 0, w / 2], [0, f, cy], [0, 0, 1.0]])
    cam_to_ego = np.eye(4)
    cam_to_ego[:3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    return K, cam_to_ego


def test_nothing_below_the_horizon_is_sky():
    """A sky whose colour runs on without an edge into a pale haze bank down to row 120: from the image
    alone the haze is sky; the horizon of a level camera (rays 3 degrees below the horizontal: row
    floor(60 + 200 tan 3 deg - 0.5) = 69 in the middle column) cuts the mask there."""
    from tacocc_prep.sky_evidence import horizon_rows

    rng = np.random.default_rng(11)
    h, w = 180, 320
    img = _texture(rng, h, w, base=95, amplitude=40, block=2)
    img[:50] = _sky_gradient(50, w, (110, 155, 235), (175, 195, 235))
    img[50:120] = (175, 195, 235)  # the sky's lowest colour, on and on
    img = _u8(img, rng, 1.0)
    K, cam_to_ego = _level_camera(h, w, 200.0, 60.0)
    rows = horizon_rows(K, cam_to_ego, w, h)
    assert rows[w // 2] == np.floor(60 + 200 * np.tan(np.deg2rad(3.0)) - 0.5)  # 69 in the middle, lower aside
    alone = sky_mask(img)
    assert alone[80:120].mean() > 0.5  # without the horizon the haze is taken for sky ...
    mask = sky_mask(img, horizon_rows=rows)
    below = np.arange(h)[:, None] > rows[None, :]
    assert not mask[below].any()  # ... with it, nothing below the horizon row of its column
    assert mask[:48].mean() > 0.98  # and the sky above it is all there


def _white_wall_scene(rng: np.random.Generator):
    """An overcast white sky (rows 0..60) and, in columns 200..320 from row 20 down to 130, a sunlit white
    wall of the same colour, with no edge between them; a textured street below and to the left."""
    h, w = 180, 320
    img = _texture(rng, h, w, base=90, amplitude=40, block=2)
    img[:60] = (226, 229, 233)
    img[20:130, 200:] = (226, 229, 233)
    return _u8(img, rng, 1.0)


def _rings(cols: range, rows: range) -> np.ndarray:
    """(N, 2) pixel coordinates (u, v) of lidar returns along rows of a spinning lidar's rings."""
    u, v = np.meshgrid(np.arange(cols.start, cols.stop, 1.5), np.asarray(rows, float))
    return np.stack([u.ravel() + 0.25, v.ravel() + 0.5], axis=1)


def test_a_wall_the_lidar_hits_is_not_sky_though_it_looks_like_it():
    """The lidar's rings cross the wall's lower part only (rows 90..126, 6 rows apart: the gaps between
    rings are the same surface); the wall rises above its top ring in the same colour, so it is a
    surface up to the top border, and the sky beside it is still found."""
    img = _white_wall_scene(np.random.default_rng(12))
    wall = (slice(20, 130), slice(200, 320))
    assert sky_mask(img)[wall].mean() > 0.5  # from the image alone the wall is sky
    hits = _rings(range(200, 320), range(90, 127, 6))
    mask = sky_mask(img, lidar_pixels=hits)
    # where no edge parts them, the full-resolution band (6 working pixels, 12 here) decides by colour
    # alone: at most a speckle in the first 7 working columns of the wall (14 here), nothing beyond
    assert mask[wall].mean() < 0.05
    assert not mask[20:130, 214:].any()
    assert mask[:56, :196].mean() > 0.98


def _wall_under_sky_scene(seed: int):
    """A pale sky (rows 0..130); a grey wall (columns 120..200, rows 60..150) whose top row 59 is 60%
    sky and 40% wall, as a camera's pixel across the edge is; beside it a facade of almost the sky's
    colour (columns 200.., rows 40..130). The lidar's rings cross the wall and the facade."""
    rng = np.random.default_rng(seed)
    img = _texture(rng, 180, 320, base=90, amplitude=40, block=2)
    sky, wall = np.array((200.0, 210, 225)), np.array((150.0, 150, 150))
    img[:130] = sky
    img[40:130, 200:] = (196, 206, 220)
    img[60:150, 120:200] = wall
    img[59, 120:200] = 0.6 * sky + 0.4 * wall
    hits = np.concatenate([_rings(range(200, 320), range(40, 129, 6)), _rings(range(120, 200), range(62, 150, 6))])
    return _u8(img, rng, 1.0), hits


@pytest.mark.parametrize("seed", [0, 1])
def test_a_pixel_mostly_sky_at_a_walls_edge_is_sky(seed):
    """The band at full resolution weighs a pixel against the sky's colour and the colour of what is
    surely not sky right beside it. A wide mean of the latter takes in the pale facade and the blended
    working cells at the wall's top, nearer the sky than the wall is, and lost the row (half of it);
    it is sky but for the last few columns beside the facade."""
    img, hits = _wall_under_sky_scene(seed)
    mask = sky_mask(img, lidar_pixels=hits)
    assert mask[59, 120:190].all()
    assert not mask[60:150, 120:200].any()
    assert mask[40:130, 200:].mean() < 0.01
    assert mask[:56, :196].mean() > 0.98


def test_every_pixel_a_return_hits_is_not_sky_and_a_lone_hit_hides_its_pixel_only():
    """Returns scattered over the open sky, 20 px apart (dust, a stray echo, each alone: two within a
    ring's gap of each other would be a surface): their own pixels are not sky, every other pixel of
    the sky still is."""
    img = _white_wall_scene(np.random.default_rng(13))
    u, v = (a.ravel() + 0.5 for a in np.meshgrid(np.arange(10, 190, 20), np.arange(8, 50, 14)))
    mask = sky_mask(img, lidar_pixels=np.stack([u, v], axis=1))
    hit = np.zeros(mask.shape, bool)
    hit[v.astype(int), u.astype(int)] = True
    assert not mask[hit].any()
    rest = np.zeros(mask.shape, bool)
    rest[:56, :196] = True
    assert mask[rest & ~hit].mean() > 0.98


@pytest.mark.parametrize(
    "kw, what",
    [
        ({"horizon_rows": np.zeros(100)}, "horizon_rows"),
        ({"horizon_rows": np.zeros((320, 1))}, "horizon_rows"),
        ({"lidar_pixels": np.zeros((5, 3))}, "lidar_pixels"),
        ({"lidar_pixels": np.zeros(10)}, "lidar_pixels"),
        ({"exposure_class": "noon"}, "exposure_class"),
    ],
)
def test_evidence_of_the_wrong_shape_is_a_one_line_error_naming_it(kw, what):
    img = _white_wall_scene(np.random.default_rng(14))
    with pytest.raises(DataError) as err:
        sky_mask(img, source="cam/y.jpg", **kw)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"cam/y.jpg: {what}")


@pytest.mark.parametrize(
    "shape, step", [((896, 1600, 3), 5), ((376, 1241, 3), 3), ((144, 256, 3), 2), ((9, 10, 3), 2), ((3, 3, 3), 2)]
)
def test_image_noise_from_the_pixels_it_reads_is_the_whole_grey_images(shape, step):
    """The noise from the rows and columns around every step-th pixel only is, to the bit, the noise of
    the whole grey image; and it measures a known noise: a flat grey with Gaussian noise of sigma s
    reads as s (in L units, 100 / 255 per grey level) to within 10%."""
    from tacocc_prep import sky_measures as measure

    rng = np.random.default_rng(shape[0])
    img = np.clip(128 + rng.normal(0, 4.0, shape), 0, 255).astype(np.uint8)
    grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32) * np.float32(100.0 / 255.0)
    assert measure.image_noise_sigma(img, step) == measure.noise_sigma(grey, step)
    # and on every grey level and sharp edges (numba's responses against numpy's, where step < 4)
    rough = rng.integers(0, 256, shape, dtype=np.uint8)
    grey_rough = cv2.cvtColor(rough, cv2.COLOR_RGB2GRAY).astype(np.float32) * np.float32(100.0 / 255.0)
    assert measure.image_noise_sigma(rough, step) == measure.noise_sigma(grey_rough, step)
    if shape[0] >= 144:
        # the three channels' independent noise averages in the grey value (weights 0.299, 0.587, 0.114)
        expected = 4.0 * np.sqrt(0.299**2 + 0.587**2 + 0.114**2) * 100.0 / 255.0
        assert abs(measure.image_noise_sigma(img, step) - expected) <= 0.1 * expected


def test_a_night_sky_lit_by_the_city_brighter_than_the_street_is_found():
    """An overcast night sky lit from below by the city (L about 47) over an unlit street (L about 10):
    the keyframe is a night one, and the night pass (the sky on the unlit side) finds nothing; the day
    pass it falls back to finds the sky, and nothing of the street."""
    from tacocc_prep import sky

    rng = np.random.default_rng(5)
    img = _texture(rng, 180, 320, base=25, amplitude=20, block=2)
    img[:55] = (112, 112, 118)
    img = _u8(img, rng, 4.0)
    assert sky.exposure(sky.working_luminance(img)) == "night"
    cfg = sky.SkyMaskConfig()
    assert not sky._pass(sky._frame(img, None, None, cfg), True, cfg)["sky"].any()
    mask = sky_mask(img, exposure_class="night")
    assert mask[:52].mean() > 0.99 and not mask[58:].any()


def test_misses_of_the_wrong_shape_are_a_one_line_error_naming_them():
    img = _white_wall_scene(np.random.default_rng(15))
    with pytest.raises(DataError) as err:
        sky_mask(img, lidar_misses=np.zeros((4, 3)), source="cam/z.jpg")
    assert "lidar_misses" in str(err.value) and "cam/z.jpg" in str(err.value) and "\n" not in str(err.value)
    from tacocc_prep.sky import sky_masks

    with pytest.raises(DataError, match="miss sets"):
        sky_masks([img, img], lidar_misses=[None])


def test_specks_the_mask_surrounds_are_filled_and_nothing_else():
    from tacocc_prep.sky import _fill_specks

    mask = np.ones((20, 30), bool)
    mask[5, 5:7] = False  # a speck of 2 pixels: filled
    mask[10:16, 10:20] = False  # a hole of 60 pixels: kept
    mask[0, 25] = False  # a speck on the border: kept (it may be the edge of something)
    out = _fill_specks(mask, 4)
    expected = mask.copy()
    expected[5, 5:7] = True
    np.testing.assert_array_equal(out, expected)


def _night_canopy_scene(seed: int):
    """A night scene 320x180: a dark blue sky across the top (Lab about 15, 3, -11), a dark grey canopy
    (about 12, 0, 1) in its lower left corner, touching it without an edge, and a lit wall (about 17.5,
    0, 3.5) below both, crossed by lidar rings every 4 rows. The canopy is within ``sky_tolerance`` of the
    sky (12 Lab units) but nearer the wall (6), and further from the wall than ``surface_tolerance``
    (so the wall does not continue up into it)."""
    rng = np.random.default_rng(seed)
    h, w = 180, 320
    img = np.zeros((h, w, 3))
    img[:60] = (34, 37, 53)
    img[30:60, :100] = (33, 32, 31)
    img[60:130] = (45, 43, 38)
    img[130:] = 30 + rng.uniform(-10, 10, (50, w, 1))  # the road, textured
    img = np.clip(img + rng.normal(0, 3.0, img.shape), 0, 255).astype(np.uint8)
    rings = np.array([(u, v) for v in range(62, 128, 4) for u in np.arange(0, w, 0.5)], float)
    return img, rings


@pytest.mark.parametrize("seed", [0, 5])
def test_a_night_seed_keeps_no_part_nearer_the_surely_not_sky_than_the_sky(seed):
    """At night the seed's pixels pass the test growth applies: a part whose colour is nearer the local
    colour of what is surely not sky (the lidar's wall) than the sky's field is no sky, though it is
    within the tolerance of that field and one smooth region with the sky."""
    img, rings = _night_canopy_scene(seed)
    from tacocc_prep import sky

    assert sky.exposure(sky.working_luminance(img)) == "night"
    mask = sky_mask(img, lidar_pixels=rings, exposure_class="night")
    assert mask[:28].all()  # the sky above the canopy ...
    assert mask[:58, 104:].all()  # ... and beside it
    assert not mask[32:60, :96].any()  # the canopy, less a 2-pixel margin
    assert not mask[61:].any()  # the wall, but for its top row


def _grey_night_stages(h: int, w: int) -> dict:
    """The stages ``_redecide`` reads, of a night image at an (h, w) working size whose sky is grey 40
    and whose not-sky is grey 80 everywhere."""
    from tacocc_prep import sky_measures as measure

    def grey(value: int) -> np.ndarray:
        return np.broadcast_to(measure.to_lab(np.full((1, 1, 3), value, np.uint8)), (h, w, 3)).copy()

    return {"size": (w, h), "night": True, "noisy": True, "sky_ref": grey(40), "other_ref": grey(80)}


def test_a_noisy_images_band_is_decided_on_a_box_of_half_the_night_blur():
    """The band of a night image is re-decided on a box-filtered copy (``band_box_scale`` times
    ``blur_sigma`` working pixels each side: 2 * round(0.75 * 2) + 1 = 5 pixels here, the image being
    twice the working width). A 3-pixel stripe of the not-sky colour (grey 80) across a sky of grey 40:
    on a 5-pixel box its columns average 3/5 stripe (grey 64), nearer the stripe in L; the columns beside
    it 2/5 (grey 56), nearer the sky. A 7-pixel box (the night pass's own blur) averages 3/7 and loses the
    stripe."""
    from dataclasses import replace

    from tacocc_prep import sky

    H, W, h, w = 40, 80, 20, 40
    image = np.full((H, W, 3), 40, np.uint8)
    image[:, 38:41] = 80
    stages = _grey_night_stages(h, w)
    up, band = np.ones((H, W), bool), np.ones((H, W), np.uint8)
    cfg = SkyMaskConfig()
    expected = np.ones((H, W), bool)
    expected[:, 38:41] = False
    np.testing.assert_array_equal(sky._redecide(up, band, image, stages, True, cfg), expected)
    wide = sky._redecide(up, band, image, stages, True, replace(cfg, band_box_scale=1.5))
    assert wide.all()


def test_a_noisy_images_band_fills_the_specks_the_sky_surrounds_up_to_its_boxs_area():
    """The box (5 x 5 pixels here, as above) makes the tests of neighbouring pixels err together, so a
    hole the sky surrounds of up to the box's area (25 pixels) is filled: a 5 x 5 hole is, a 6 x 6 hole
    (36) and a 5 x 6 one (30) are not, nor a hole at the border. The holes are left out of the band, so
    only the filling decides them."""
    from tacocc_prep import sky

    H, W, h, w = 40, 80, 20, 40
    image = np.full((H, W, 3), 40, np.uint8)
    stages = _grey_night_stages(h, w)
    up = np.ones((H, W), bool)
    holes = {"5x5": (slice(5, 10), slice(5, 10)), "6x6": (slice(5, 11), slice(30, 36))}
    holes.update({"5x6": (slice(20, 25), slice(5, 11)), "border": (slice(0, 3), slice(60, 63))})
    for hole in holes.values():
        up[hole] = False
    kept = sky._redecide(up, up.astype(np.uint8), image, stages, True, SkyMaskConfig())
    assert kept[holes["5x5"]].all()
    for name in ("6x6", "5x6", "border"):
        assert not kept[holes[name]].any(), name
    assert kept.sum() == H * W - 36 - 30 - 9


def _night_corner_scene(seed: int):
    """A night scene 320x180 with no edge to part its regions: an unlit wall (Lab about 14.6, -0.6, 3.5)
    fills the frame but for a dark blue sky in its top right corner (about 13.9, 2.1, -6: 10 Lab units
    from the wall, a step the night pass's blur leaves below the edge threshold) and a textured road
    below row 130; lidar rings every 4 rows cross the wall from row 30 down, below the sky."""
    rng = np.random.default_rng(seed)
    h, w = 180, 320
    img = np.zeros((h, w, 3))
    img[:] = (38, 37, 32)
    img[:24, 240:] = (34, 35, 44)
    img[130:] = 30 + rng.uniform(-10, 10, (50, w, 1))
    img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
    rings = np.array([(u, v) for v in range(30, 128, 4) for u in np.arange(0, w, 0.5)], float)
    return img, rings


@pytest.mark.parametrize("seed", [1, 8])
def test_a_blue_night_sky_in_one_smooth_region_with_an_unlit_wall_is_not_the_wall(seed):
    """The wall and the sky are one smooth region at night, most of it the lidar's surface, so the region
    rule takes it whole and finds no sky; the corner is blue and bluer than the wall the lidar hits by
    more than ``night_blue_margin``, so it is not that surface, and it is the sky."""
    from dataclasses import replace

    from tacocc_prep import sky

    img, rings = _night_corner_scene(seed)
    assert sky.exposure(sky.working_luminance(img)) == "night"
    colour_blind = replace(sky.SkyMaskConfig(), night_blue_b=-100.0)  # the rule off: no pixel that blue
    assert not sky_mask(img, colour_blind, lidar_pixels=rings, exposure_class="night").any()
    mask = sky_mask(img, lidar_pixels=rings, exposure_class="night")
    assert mask[2:22, 244:318].mean() > 0.97  # the sky, less a margin at its edges
    assert not mask[:, :232].any() and not mask[30:].any()  # the wall and the road


def _night_overhead_scene(seed: int, canopy: bool, pocket: bool):
    """A night scene 320x180: a dark blue sky (Lab about 11.8, 4.0, -10.9) down to a textured road at
    row 120, and either an unlit canopy overhead (about 6.7, -3.3, 3.9: green-grey, not blue) over
    its top left 220 x 100 pixels, larger than the sky, or a crown across rows 30-60 on two trunks
    that encloses a pocket of the sky between them (columns 110-210 down to the road), with lidar
    rings every 4 rows on the crown and the trunks."""
    rng = np.random.default_rng(seed)
    h, w = 180, 320
    dark = (18, 22, 14)
    img = np.zeros((h, w, 3))
    img[:] = (28, 30, 46)
    rings = []
    if canopy:
        img[:100, :220] = dark
    if pocket:
        img[30:60, 100:220] = dark
        img[60:120, 100:110] = dark
        img[60:120, 210:220] = dark
        rings = [(u, v) for v in range(31, 60, 4) for u in np.arange(100, 220, 0.5)]
        rings += [(u, v) for v in range(61, 119, 4) for lo in (100, 210) for u in np.arange(lo, lo + 10, 0.5)]
    img[120:] = 30 + rng.uniform(-10, 10, (60, w, 1))
    img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
    return img, (np.array(rings, float) if rings else None), np.full(w, 119.0)


@pytest.mark.parametrize("seed", [1, 8])
def test_an_unlit_canopy_overhead_at_night_is_not_the_sky_seed(seed):
    """At night an unlit canopy is as smooth as the sky and darker, so it passes the night pass's tests,
    and larger than the sky it is the main seed, with the blue sky joining it. Only the seed's blue parts
    (mean b* below ``night_blue_b``) are kept: the sky without the canopy."""
    from dataclasses import replace

    from tacocc_prep import sky

    img, _, horizon = _night_overhead_scene(seed, canopy=True, pocket=False)
    assert sky.exposure(sky.working_luminance(img)) == "night"
    blind = replace(sky.SkyMaskConfig(), night_blue_b=50.0)  # any colour is blue: the rule off
    before = sky_mask(img, blind, horizon_rows=horizon, exposure_class="night")
    assert before[:96, :216].all() and before[:116, 224:].all()  # the canopy taken with the sky
    mask = sky_mask(img, horizon_rows=horizon, exposure_class="night")
    assert not mask[:96, :216].any()  # the canopy, less a margin at its edges
    assert mask[:116, 224:].all() and mask[104:116, 4:216].all()  # the sky beside it and below it
    assert not mask[120:].any()


@pytest.mark.parametrize("seed", [1, 3])
def test_a_blue_pocket_of_the_night_sky_under_a_crown_joins_the_sky(seed):
    """The sky between two trunks under a crown is cut off from the rest (the crown and the trunks are
    the lidar's surface, the road is below the horizon), so growth from the seed cannot reach it; by
    night a blue pocket that passes growth's test is sky too."""
    from dataclasses import replace

    from tacocc_prep import sky

    img, rings, horizon = _night_overhead_scene(seed, canopy=False, pocket=True)
    evidence = dict(horizon_rows=horizon, lidar_pixels=rings, exposure_class="night")
    without = sky_mask(img, replace(sky.SkyMaskConfig(), night_pocket_px=10**6), **evidence)
    assert not without[64:116, 114:206].any() and without[:26].all()
    mask = sky_mask(img, **evidence)
    assert mask[64:116, 114:206].all()  # the pocket, less a margin
    assert mask[:26].all() and mask[:116, :96].all()  # the sky around the crown
    assert not mask[34:56, 104:216].any() and not mask[64:116, 102:108].any()  # the crown, a trunk


@pytest.mark.parametrize("seed", [1, 2])
def test_the_night_seed_may_start_just_below_a_lidar_surface_on_the_top_row(seed):
    """A crown's lower edge overhead, two pixels tall (one working row) and hit by the lidar, takes the
    top row above a slot of night sky between two crowns: the slot's seed reaches the top border's second
    row, not its first, and is the sky seed all the same (``night_top_rows`` is 2)."""
    from dataclasses import replace

    from tacocc_prep import sky

    rng = np.random.default_rng(seed)
    h, w = 180, 320
    dark = (18, 22, 14)
    img = np.zeros((h, w, 3))
    img[:] = (28, 30, 46)
    img[:2] = dark
    img[:100, :60] = dark
    img[:100, 260:] = dark
    rings = [(u, v) for v in (0, 1) for u in np.arange(0, w, 0.5)]
    rings += [(u, v) for v in range(1, 100, 4) for lo in (0, 260) for u in np.arange(lo, lo + 60, 0.5)]
    img[120:] = 30 + rng.uniform(-10, 10, (60, w, 1))
    img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
    evidence = dict(horizon_rows=np.full(w, 119.0), lidar_pixels=np.array(rings, float), exposure_class="night")
    assert not sky_mask(img, replace(sky.SkyMaskConfig(), night_top_rows=1), **evidence).any()
    mask = sky_mask(img, **evidence)
    assert mask[4:116, 64:256].all()  # the slot, less a margin
    assert not mask[:2].any() and not mask[:100, :56].any() and not mask[:100, 264:].any()  # the crowns
    assert not mask[120:].any()


def test_mean_per_label_by_hand():
    from tacocc_prep import sky

    lbl = np.array([[0, 1, 1], [2, 2, 0]])
    values = np.array([[5.0, 1.0, 3.0], [-4.0, -2.0, 7.0]])
    np.testing.assert_allclose(sky._mean_per_label(lbl, 4, values), [6.0, 2.0, -3.0, 0.0])


def test_a_night_image_keeps_the_larger_sky_of_its_two_passes(monkeypatch):
    """A night image is looked at by night and by day (a dark sky or one lit by the city); a dim or day one
    by its first pass alone when that finds a sky."""
    from tacocc_prep import sky

    img = np.full((90, 160, 3), 40, np.uint8)
    cfg = sky.SkyMaskConfig()
    f = sky._frame(img, None, None, cfg)
    sizes = {True: 30, False: 0}  # sky pixels the night (True) and the day (False) pass find
    calls = []

    def fake_pass(frame, night, cfg):
        calls.append(night)
        out = np.zeros((90, 160), bool)
        out.flat[: sizes[night]] = True
        return {"sky": out, "night": night}

    monkeypatch.setattr(sky, "_pass", fake_pass)
    for night_px, day_px, kind, want_night, want_calls in [
        (30, 500, "night", False, [True, False]),  # the day pass's larger sky
        (500, 30, "night", True, [True, False]),  # the night pass's larger sky
        (0, 30, "night", False, [True, False]),  # nothing by night: by day
        (30, 500, "dim", False, [False]),  # a dim image: by day, which found a sky
        (30, 0, "dim", True, [False, True]),  # ... and by night when it finds none
        (30, 500, "day", False, [False]),
    ]:
        sizes.update({True: night_px, False: day_px})
        calls.clear()
        out = sky._working_mask(img, None, None, cfg, kind, f)
        assert out["night"] is want_night and calls == want_calls, kind
        assert out["noisy"] is (kind == "night")
