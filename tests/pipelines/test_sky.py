"""Sky masks: hand-made images whose sky is known by construction, and the synthetic world's ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipelines.sky import SkyMaskConfig, sky_mask
from tacocc.errors import DataError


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
    assert not mask[band + 2:].any()  # ... and nothing two rows below it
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
        img[roof:, x:x + bw] = facade
        sky[roof:, x:x + bw] = False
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
    assert not mask[2 * img.shape[0] // 3:].any()
    assert (mask & ~truth).sum() <= 0.002 * truth.sum()  # errs towards "not sky"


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
    assert not mask[band + 3:].any()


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


@pytest.mark.parametrize("bad, what", [
    (np.zeros((40, 60, 3), np.float32), "dtype"),
    (np.zeros((40, 60), np.uint8), "shape"),
    (np.zeros((40, 60, 4), np.uint8), "shape"),
    (np.zeros((4, 60, 3), np.uint8), "too small"),
    ([[0, 0, 0]], "numpy array"),
])
def test_bad_input_is_a_one_line_error_naming_the_argument(bad, what):
    with pytest.raises(DataError) as err:
        sky_mask(bad, source="cam/x.jpg")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("cam/x.jpg: image_rgb") and what in msg


# --- the synthetic world's ground truth ------------------------------------------------------------

def _synth_images(root: Path):
    """(lighting, image RGB, true sky mask) for every keyframe camera image of a `tacocc-prep synth` run."""
    tables = root / "nuscenes" / "v1.0-trainval"
    logfile = {r["token"]: r["logfile"] for r in json.loads((tables / "log.json").read_text())}
    lighting = {s["name"]: s["lighting"] for s in json.loads((root / "ground_truth" / "scenes.json").read_text())}
    scenes = json.loads((tables / "scene.json").read_text())
    log_lighting = {logfile[s["log_token"]]: lighting[s["name"]] for s in scenes}
    for jpg in sorted((root / "nuscenes" / "samples").glob("CAM_*/*.jpg")):
        truth = cv2.imread(str(root / "ground_truth" / "cameras" / jpg.parent.name / f"{jpg.stem}_class.png"),
                           cv2.IMREAD_UNCHANGED)
        image = cv2.cvtColor(cv2.imread(str(jpg)), cv2.COLOR_BGR2RGB)
        yield log_lighting[jpg.name.split("__")[0]], image, truth == 255


def test_synthetic_world_day_and_dusk_iou(synth_dir):
    """Measured on this fixture (320x180, seed 7): pooled IoU 0.955 day, 0.955 dusk, precision >= 0.995;
    the bounds leave room for renderer changes, not for a method that stops working."""
    counts = {}
    for lighting, image, truth in _synth_images(synth_dir):
        mask = sky_mask(image)
        c = counts.setdefault(lighting, np.zeros(5))
        c += [(mask & truth).sum(), (mask | truth).sum(), mask.sum(), truth.sum(), truth.size]
    assert set(counts) == {"day", "dusk"}
    for lighting, bound in [("day", 0.90), ("dusk", 0.85)]:
        inter, union, predicted, actual, pixels = counts[lighting]
        assert actual >= 0.05 * pixels  # the fixture shows enough sky for the bound to mean something
        assert inter / union >= bound, lighting
        assert inter / predicted >= 0.97, lighting  # precision: sky never spills onto the street


@pytest.mark.parametrize("shape", [(90, 160, 3), (3000, 3), (7, 3)])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_three_channel_sums_are_numpys_reductions_bit_for_bit(shape, dtype):
    from pipelines.sky_measures import norm3 as _norm3, sum3 as _sum3

    x = (np.random.default_rng(3).standard_normal(shape) * 37).astype(dtype)
    assert np.array_equal(_sum3(x), x.sum(-1))
    assert np.array_equal(_norm3(x), np.linalg.norm(x, axis=-1))
