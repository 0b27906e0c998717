"""`tacocc-prep nuscenes --occ3d-root` on the synthetic world: Occ3D labels and masks in the cache, everything
in the ego frame, and bad labels named."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from tacocc.cache.dataset import CacheDataset
from tacocc.geometry import invert_transform
from tacocc.grid import occ3d_grid
from tacocc.occ3d import FREE, from_challenge, labels_path, read_labels

G3 = occ3d_grid()


def run_cli(args) -> int:
    from tacocc_prep.cli import main

    return main(args)


def _rows(cache: Path) -> dict:
    ds = CacheDataset(cache)
    return {ds.tokens[i]: ds[i] for i in range(len(ds))}


def test_manifest_and_labels(occ3d_cache, synth_dir):
    m = json.loads((occ3d_cache / "manifest.json").read_text())
    assert (
        m["labelset"] == "occ3d" and m["counts"]["written"] == 6 and m["counts"]["by_split"] == {"train": 3, "val": 3}
    )
    assert tuple(m["config"]["label_range"]) == G3.pc_range and m["source"]["occ3d_root"].endswith("occ3d")
    for token, row in _rows(occ3d_cache).items():
        frame = read_labels(labels_path(synth_dir / "occ3d", row["scene_name"], token))
        assert row["labelset"] == "occ3d" and row["labels"].shape == (200, 200, 16)
        assert np.array_equal(row["labels"], from_challenge(frame.semantics))  # free 0 .. others 17
        assert np.array_equal(row["mask_camera"], frame.mask_camera) and np.array_equal(
            row["mask_lidar"], frame.mask_lidar
        )
        assert row["label_counts"][0] == (frame.semantics == FREE).sum() and len(row["label_counts"]) == 19


def test_points_and_cameras_are_in_the_ego_frame(occ3d_cache, synth_cache):
    """Against the SurroundOcc cache of the same world (lidar frame): the same points moved by the
    calibration (away from the crop boundaries, where the two ranges differ), and camera matrices that
    map an ego point where the lidar-frame matrices map the same point in the lidar frame."""
    ego, lidar = _rows(occ3d_cache), _rows(synth_cache)
    assert ego.keys() == lidar.keys()
    for token, e in ego.items():
        l = lidar[token]
        lidar_to_ego = l["lidar_to_ego"].astype(np.float64)
        assert np.allclose(e["lidar_to_ego"], np.eye(4))
        assert G3.contains_points(e["points"]).all()
        moved = l["points"][:, :3] @ lidar_to_ego[:3, :3].T + lidar_to_ego[:3, 3]

        def core(p):
            keep = (np.abs(p[:, 0]) < 38) & (np.abs(p[:, 1]) < 38) & (p[:, 2] > -0.8) & (p[:, 2] < 3.5)
            return {tuple(r) for r in np.round(p[keep], 3).tolist()}

        a, b = core(e["points"][:, :3].astype(np.float64)), core(moved)
        assert len(a) > 10000 and len(a ^ b) <= 0.001 * len(a)
        pts = np.c_[np.random.default_rng(0).uniform(-20, 20, (50, 3)), np.ones(50)]
        for c in range(6):
            via_ego = (e["lidar_to_image"][c].astype(np.float64) @ pts.T).T
            via_lidar = (l["lidar_to_image"][c].astype(np.float64) @ invert_transform(lidar_to_ego) @ pts.T).T
            assert np.allclose(via_ego, via_lidar, rtol=1e-4, atol=1e-3)


def _broken_labels(synth_dir: Path, tmp_path: Path) -> Path:
    """A copy of the synthetic world's occ3d/ folder (small); the dataroot stays the original."""
    root = tmp_path / "occ3d"
    shutil.copytree(synth_dir / "occ3d", root)
    return root


def _val_token(root: Path):
    ann = json.loads((root / "annotations.json").read_text())
    scene = ann["val_split"][0]
    return scene, list(ann["scene_infos"][scene])[-1]


def _resave(path: Path, **change) -> None:
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays.update(change)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    np.savez_compressed(path, **arrays)


CASES = {
    "no mask_camera": (lambda p: _resave(p, mask_camera=None), "missing array 'mask_camera'"),
    "wrong shape": (
        lambda p: _resave(p, semantics=np.full((200, 200, 8), 17, np.uint8)),
        "semantics has shape (200, 200, 8)",
    ),
    "wrong dtype": (
        lambda p: _resave(p, semantics=np.full((200, 200, 16), 17, np.int32)),
        "semantics must be uint8, got int32",
    ),
    "no labels": (lambda p: p.unlink(), "no Occ3D labels for this sample"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_labels_are_named_and_skippable(case, synth_dir, tmp_path, capsys):
    root = _broken_labels(synth_dir, tmp_path)
    scene, token = _val_token(root)
    damage, message = CASES[case]
    bad = labels_path(root, scene, token)
    damage(bad)
    base = [
        "nuscenes",
        "--dataroot",
        str(synth_dir / "nuscenes"),
        "--occ3d-root",
        str(root),
        "--split",
        "val",
        "--quiet",
        "--samples-per-shard",
        "1",
    ]
    assert run_cli([*base, "--out", str(tmp_path / "stop")]) == 1
    err = capsys.readouterr().err.strip().splitlines()[0]
    assert message in err and str(bad) in err and token in err
    assert run_cli([*base, "--out", str(tmp_path / "skip"), "--on-error", "skip"]) == 0
    m = json.loads((tmp_path / "skip" / "manifest.json").read_text())
    assert m["counts"]["written"] == 2 and m["skipped"][0]["token"] == token and message in m["skipped"][0]["reason"]


def test_annotations_give_the_splits_without_splits_json(synth_dir, tmp_path):
    """An Occ3D user's dataroot has no splits.json; the release's annotations.json lists the splits."""
    data = tmp_path / "nuscenes"
    shutil.copytree(synth_dir / "nuscenes" / "v1.0-trainval", data / "v1.0-trainval")
    (data / "v1.0-trainval" / "splits.json").unlink()
    for sub in ("samples", "sweeps", "maps", "lidarseg"):  # the folders the tables name
        (data / sub).symlink_to(synth_dir / "nuscenes" / sub)
    out = tmp_path / "c"
    assert (
        run_cli(
            [
                "nuscenes",
                "--dataroot",
                str(data),
                "--occ3d-root",
                str(synth_dir / "occ3d"),
                "--split",
                "val",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    assert json.loads((out / "manifest.json").read_text())["counts"]["by_split"] == {"val": 3}


def test_one_label_source(synth_dir, tmp_path, capsys):
    with pytest.raises(SystemExit):
        run_cli(
            [
                "nuscenes",
                "--dataroot",
                str(synth_dir / "nuscenes"),
                "--occ-root",
                str(synth_dir / "occupancy"),
                "--occ3d-root",
                str(synth_dir / "occ3d"),
                "--out",
                str(tmp_path / "x"),
            ]
        )
    assert "not allowed with argument" in capsys.readouterr().err
