"""Sky masks against the synthetic world's hidden truth and hand-labelled real frames, the previous
method beside the new one in the same run.

    python benchmarks/bench_sky.py [--data DIR | --scenes 8 --frames 2 --image-size 400x225 --seed 0]
                                   [--real DIR] [--pictures DIR] [--skip-synthetic]

Synthetic: DATASET is a `tacocc-prep synth` output (default: one is generated into a temporary
directory). Every keyframe camera image is read at its full size; the truth of
``samples/<CH>/<stem>.jpg`` is ``ground_truth/cameras/<CH>/<stem>_class.png == 255`` (no ray hit); its
lighting and sky come from its scene (``ground_truth/scenes.json``). The evidence prep passes (the
horizon from the calibration; the returns of the keyframe and its 9 sweeps that denoising keeps or drops
only for lying outside the grid, less the earlier ones the keyframe sees through, projected into the
image; the directions the keyframe's beams missed) is computed by prep's own functions.

Real (``--real``, the real-data folder): the hand-drawn polygons of ``benchmarks/data/real_sky_labels.json``
(pixels in its ignore regions and within its boundary band of an edge are not scored). SemanticKITTI
frames have calibration and the scan of frame 0: image 000000 gets that scan, image 000005 the same scan
carried to frame 5 by the poses (right for the static world, the scan of frame 5 not being there). The
three single images have neither. "lidar-hit pixels marked sky" counts the pixels that a return projects
to: with the lidar given to the method, only the returns of the rings held out (the odd rings given, the
even ones scored, then the other way round), so that the figure says something. The misses come from the
whole scan, as prep has them (a held-out ring's return lies in a bin that is not missed).

Methods: "before" (the previous `pipelines/sky.py`, image only: ``benchmarks/sky_before.py``); "image
only" (`sky_mask` without evidence); "prep" (`sky_mask` with the horizon and the lidar, as prep calls
it); "top 40%" as a floor. Columns: pooled IoU, precision and recall sum intersections and unions over
all images of a group; "no-sky ok" counts the images with under 0.5% true sky whose mask is as small;
ms per image on one thread (OpenCV and BLAS limited to one), decoding excluded. With ``--pictures``, one
picture per real image (mask in blue, missed sky in red, ignored pixels grey), downscaled to 620 px.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Callable, Dict, List, Optional  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
LABELS = Path(__file__).resolve().parent / "data" / "real_sky_labels.json"
LIGHTINGS = ("day", "dusk", "night")


@dataclass
class Item:
    group: str  # lighting (synthetic) or "KITTI" / "single" (real)
    name: str
    image: np.ndarray  # (H, W, 3) RGB
    truth: np.ndarray  # (H, W) bool
    ignore: np.ndarray  # (H, W) bool, not scored
    evidence: Dict[str, np.ndarray] = field(default_factory=dict)  # horizon_rows, lidar_pixels
    held_out: List[tuple] = field(default_factory=list)  # (given lidar_pixels, scored lidar_pixels)


# --- synthetic ---------------------------------------------------------------------------------------
def synthetic_items(root: Path) -> List[Item]:
    """Every keyframe camera image of a `tacocc-prep synth` output with its truth and prep's evidence."""
    from tacocc_prep.cameras import ImageGeometry, camera_matrices, read_image
    from tacocc_prep.lidar import aggregate_refs, denoise
    from tacocc_prep.nuscenes_reader import build_tasks, open_nuscenes, read_splits
    from tacocc_prep.prep_config import tiny
    from tacocc_prep.sky import keyframe_exposure
    from tacocc_prep.sky_evidence import prep_evidence

    dataroot = root / "nuscenes"
    nusc = open_nuscenes(dataroot, "v1.0-trainval")
    lidar = tiny().lidar
    tasks = build_tasks(nusc, read_splits(dataroot, "v1.0-trainval"), None, root / "occupancy", lidar.nsweeps)
    scenes = {s["name"]: s for s in json.loads((root / "ground_truth" / "scenes.json").read_text())}
    items = []
    for task in tasks:
        agg = aggregate_refs(task.sweeps, task.token, lidar)
        seen = denoise(agg, lidar).surface_returns  # as prep: kept, or only outside the grid
        scene = scenes[task.scene_name]
        images = [np.ascontiguousarray(read_image(cam.path, task.token)) for cam in task.cameras]
        kind = keyframe_exposure(images)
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
        for cam, rgb, ev in zip(task.cameras, images, evidence):
            stem = Path(cam.path).stem
            cls = cv2.imread(
                str(root / "ground_truth" / "cameras" / cam.channel / f"{stem}_class.png"), cv2.IMREAD_UNCHANGED
            )
            items.append(
                Item(
                    scene["lighting"],
                    str(scene.get("sky", {}).get("kind", "")),
                    rgb,
                    cls == 255,
                    np.zeros((H, W), bool),
                    {"exposure_class": kind, **_evidence(ev)},
                )
            )
    return items


def _evidence(ev) -> dict:
    """``sky_mask``'s keyword arguments from one camera's ``CameraEvidence``."""
    return {"horizon_rows": ev.horizon_rows, "lidar_pixels": ev.lidar_pixels, "lidar_misses": ev.miss_pixels}


# --- real ----------------------------------------------------------------------------------------------
def _rasterise(entry: dict, band: int):
    w, h = entry["size"]

    def fill(polys):
        m = np.zeros((h, w), np.uint8)
        for p in polys:
            cv2.fillPoly(m, [np.asarray(p, np.int32)], 1)
        return m.astype(bool)

    edges = np.zeros((h, w), np.uint8)
    for p in entry["sky"] + entry["not_sky"]:
        cv2.polylines(edges, [np.asarray(p, np.int32)], True, 1, 1)
    if band > 0:
        edges = cv2.dilate(edges, np.ones((2 * band + 1, 2 * band + 1), np.uint8))
    return fill(entry["sky"]) & ~fill(entry["not_sky"]), fill(entry["ignore"]) | edges.astype(bool)


def kitti_rings(points: np.ndarray) -> np.ndarray:
    """(N,) ring index of a KITTI scan stored ring by ring: each ring's azimuth sweeps once around,
    so a ring ends where the azimuth jumps back by more than pi (jumps closer than 500 points apart are
    noise at the seam)."""
    az = np.arctan2(points[:, 1], points[:, 0])
    starts = [0]
    for j in np.flatnonzero(np.diff(az) < -np.pi) + 1:
        if j - starts[-1] > 500:
            starts.append(int(j))
    return np.repeat(np.arange(len(starts)), np.diff(starts + [len(points)]))


def real_items(real: Path) -> List[Item]:
    from tacocc import semantickitti as kitti
    from tacocc.geometry import invert_transform
    from tacocc_prep.prep_config import for_preset
    from tacocc_prep.sky_evidence import prep_evidence

    labels = json.loads(LABELS.read_text())
    items = []
    for rel, entry in labels["images"].items():
        path = real / rel
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SystemExit(f"{path}: missing or unreadable (is --real the real-data folder?)")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        if list(rgb.shape[1::-1]) != entry["size"]:
            raise SystemExit(f"{path}: {rgb.shape[1]}x{rgb.shape[0]}, the labels are for {entry['size']}")
        truth, ignore = _rasterise(entry, labels["boundary_band_px"])
        item = Item("single", rel, rgb, truth, ignore)
        if "/sequences/" in rel:
            seq, frame = path.parent.parent, int(path.stem)
            calib = kitti.read_calib(seq / "calib.txt")
            K, l2c = kitti.velodyne_to_camera2(calib)
            scan = np.fromfile(seq / "velodyne" / "000000.bin", dtype="<f4").reshape(-1, 4)
            xyz = scan[:, :3].astype(np.float64)
            if frame != 0:  # scan 0 carried to frame `frame` through the poses (static world)
                poses = kitti.read_poses(seq / "poses.txt")
                Tr = calib["Tr"]
                velo = invert_transform(Tr) @ poses @ Tr
                T = invert_transform(velo[frame]) @ velo[0]
                xyz = xyz @ T[:3, :3].T + T[:3, 3]
            H, W = rgb.shape[:2]
            ground = for_preset("kitti").lidar.ground_z  # the points prep passes to the sky mask
            sensor = for_preset("kitti").lidar.sensor
            whole = prep_evidence(
                xyz, [K], [l2c], np.eye(4), ground, W, H, from_keyframe=np.ones(len(xyz), bool), sensor=sensor
            )
            rings = kitti_rings(scan)
            halves = [prep_evidence(xyz[rings % 2 == r], [K], [l2c], np.eye(4), ground, W, H)[0][1] for r in (0, 1)]
            item = Item(
                "KITTI",
                rel,
                rgb,
                truth,
                ignore,
                _evidence(whole[0]),
                [(halves[1], halves[0]), (halves[0], halves[1])],
            )
        items.append(item)
    return items


# --- scoring ---------------------------------------------------------------------------------------------
def _hit_mask(pixels: np.ndarray, shape) -> np.ndarray:
    m = np.zeros(shape, bool)
    u, v = np.floor(pixels[:, 0]).astype(np.int64), np.floor(pixels[:, 1]).astype(np.int64)
    m[v, u] = True
    return m


@dataclass
class Tally:
    n: int = 0
    inter: int = 0
    union: int = 0
    pred: int = 0
    true: int = 0
    nosky: int = 0
    nosky_ok: int = 0
    hits: int = 0
    hits_sky: int = 0
    seconds: float = 0.0

    def row(self, name: str, group: str) -> str:
        hit = f"{self.hits_sky / self.hits:.4f}" if self.hits else "-"
        return (
            f"| {name} | {group} | {self.n} | {self.inter / max(self.union, 1):.3f} | "
            f"{self.inter / max(self.pred, 1):.3f} | {self.inter / max(self.true, 1):.3f} | "
            f"{self.nosky_ok}/{self.nosky} | {hit} | {1e3 * self.seconds / max(self.n, 1):.1f} |"
        )


def evaluate(
    method: Callable, items: List[Item], evidence: bool, pictures: Optional[Path] = None, tag: str = ""
) -> Dict[str, Tally]:
    """{group: Tally}, also {"group / name": Tally} (a synthetic image's name is its sky's kind); the
    first call is a warm-up, not timed."""
    method(items[0].image, **(items[0].evidence if evidence else {}))
    out: Dict[str, Tally] = defaultdict(Tally)
    for it in items:
        kw = it.evidence if evidence else {}
        t0 = time.process_time()
        mask = method(it.image, **kw)
        dt = time.process_time() - t0
        valid = ~it.ignore
        for t in (out[it.group], out["all"], out[f"{it.group} / {it.name}"]):
            t.n += 1
            t.inter += int((mask & it.truth & valid).sum())
            t.union += int(((mask | it.truth) & valid).sum())
            t.pred += int((mask & valid).sum())
            t.true += int((it.truth & valid).sum())
            t.seconds += dt
            if it.truth.mean() < 0.005:
                t.nosky += 1
                t.nosky_ok += int(mask.mean() < 0.005)
        if "lidar_pixels" in it.evidence:
            # with the lidar given, score held-out rings only; without it, every return is held out
            pairs = (
                [(given, scored) for given, scored in it.held_out]
                if evidence
                else [(None, it.evidence["lidar_pixels"])]
            )
            for given, scored in pairs:
                m = mask if given is None else method(it.image, **{**kw, "lidar_pixels": given})
                hit = _hit_mask(scored, mask.shape)
                for t in (out[it.group], out["all"], out[f"{it.group} / {it.name}"]):
                    t.hits += int(hit.sum())
                    t.hits_sky += int((m & hit).sum())
        if pictures is not None:
            _picture(it, mask, pictures / f"{tag}__{it.name.replace('/', '_')}.jpg")
    return out


def _picture(it: Item, mask: np.ndarray, path: Path) -> None:
    """The mask on the image (blue), missed sky (red), ignored pixels greyed; 620 px wide."""
    img = it.image.astype(np.float32)
    scored = ~it.ignore
    img[mask] = 0.45 * img[mask] + 0.55 * np.array([40, 90, 255])
    missed = it.truth & ~mask & scored
    img[missed] = 0.45 * img[missed] + 0.55 * np.array([255, 40, 40])
    img[it.ignore] = 0.6 * img[it.ignore] + 0.4 * 128
    out = np.clip(img, 0, 255).astype(np.uint8)
    h, w = out.shape[:2]
    out = cv2.resize(out, (620, int(round(h * 620 / w))), interpolation=cv2.INTER_AREA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])


def top_fraction(image_rgb: np.ndarray, fraction: float = 0.4, **_) -> np.ndarray:
    mask = np.zeros(image_rgb.shape[:2], bool)
    mask[: int(round(fraction * image_rgb.shape[0]))] = True
    return mask


def print_table(title: str, rows: List[str]) -> None:
    print(f"\n{title}\n")
    print(
        "| method | group | images | pooled IoU | precision | recall | no-sky ok | lidar-hit pixels marked sky | cpu ms/image |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(r)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 2)[2],
    )
    p.add_argument("--data", type=Path, help="a tacocc-prep synth output (default: generate one)")
    p.add_argument("--scenes", type=int, default=8, help="scenes to generate (lighting cycles day, dusk, day, night)")
    p.add_argument("--frames", type=int, default=2, help="keyframes per generated scene")
    p.add_argument("--image-size", default="400x225")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--real", type=Path, help="the real-data folder (holds semantickitti/ and images/)")
    p.add_argument("--pictures", type=Path, help="write a picture of every real mask here")
    p.add_argument("--skip-synthetic", action="store_true")
    args = p.parse_args()
    cv2.setNumThreads(1)

    import sky_before

    from tacocc_prep.sky import sky_mask

    def before(image, **_):
        return sky_before.sky_mask(image)

    methods = [
        ("before (image only)", before, False),
        ("image only", sky_mask, False),
        ("prep (horizon + lidar)", sky_mask, True),
        ("top 40%", top_fraction, False),
    ]

    if not args.skip_synthetic:
        with tempfile.TemporaryDirectory() as tmp:
            root = args.data
            if root is None:
                from tacocc_prep.cli import main as prep

                root = Path(tmp) / "synth"
                prep(
                    [
                        "synth",
                        "--out",
                        str(root),
                        "--scenes",
                        str(args.scenes),
                        "--frames",
                        str(args.frames),
                        "--sweeps",
                        "9",
                        "--image-size",
                        args.image_size,
                        "--seed",
                        str(args.seed),
                        "--quiet",
                    ]
                )
            items = synthetic_items(root)
        h, w = items[0].image.shape[:2]
        rows, kinds = [], []
        for name, fn, ev in methods:
            res = evaluate(fn, items, ev)
            rows += [res[g].row(name, g) for g in LIGHTINGS if g in res]
            kinds += [res[g].row(name, g) for g in sorted(res) if " / " in g] if fn is not top_fraction else []
        print_table(f"synthetic world: {len(items)} images of {w}x{h} from {args.data or 'a generated dataset'}", rows)
        print_table("synthetic world by lighting and sky", kinds)

    if args.real is not None:
        items = real_items(args.real)
        rows = []
        for name, fn, ev in methods:
            res = evaluate(fn, items, ev, args.pictures, name.split(" ")[0])
            rows += [res[g].row(name, g) for g in ("KITTI", "single", "all") if g in res]
        n_kitti = sum(it.group == "KITTI" for it in items)
        print_table(
            f"real frames: {len(items)} hand-labelled images ({n_kitti} SemanticKITTI image_2 with "
            f"calibration and lidar, {len(items) - n_kitti} single images without)",
            rows,
        )
        if args.pictures is not None:
            print(f"\npictures of every mask: {args.pictures}")


if __name__ == "__main__":
    main()
