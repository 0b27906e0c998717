"""Which cache columns each stage reads, and the refusal of a cache whose voxels are on another grid."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from tacocc.errors import DataError
from tacocc.model.config import occ3d, paper, tiny
from tacocc.presets import PRESETS, model_config
from tacocc.train.columns import POINTS, VOXELS, prediction_columns, training_columns
from tacocc.train.loop import check_cache


def test_training_reads_the_voxels_and_neither_points_nor_sky_masks_without_rendering():
    cols = set(training_columns(tiny()))
    assert set(VOXELS) <= cols and {"images", "lidar_to_image", "labels", "camera_names"} <= cols
    assert not cols & {"points", "num_points", "sky_masks", "intrinsics", "lidar_to_camera", "label_counts"}
    assert not cols & {"mask_camera", "mask_lidar"}


def test_the_rendering_module_depth_supervision_and_the_points_path_add_what_they_use():
    rendering = set(training_columns(paper()))
    assert {"sky_masks", *POINTS, *VOXELS} <= rendering
    assert set(POINTS) <= set(training_columns(model_config("tiny/l_pc"))) >= {"sky_masks"}
    depth = tiny()
    assert set(POINTS) <= set(training_columns(replace(depth, loss=replace(depth.loss, depth_weight=0.1))))
    points = set(training_columns(tiny(), cached_voxels=False))
    assert set(POINTS) <= points and not points & set(VOXELS)
    masked = occ3d()
    assert "mask_camera" in training_columns(replace(masked, loss=replace(masked.loss, visibility_mask="camera")))


def _manifest(voxel_size, cap=None, preset="tiny"):
    grid = PRESETS[preset].lidar_grid
    return {
        "format_version": 5,
        "labelset": "nuscenes",
        "config": {
            "preset": preset,
            "image_height": 144,
            "image_width": 256,
            "label_range": [-50.0, -50.0, -5.0, 50.0, 50.0, 3.0],
            "label_voxel": [0.5, 0.5, 0.5],
            "voxel_range": list(grid.pc_range),
            "voxel_size": list(voxel_size),
            "max_points_per_voxel": cap,
        },
        "source": {"dataroot": "/data/nuscenes", "occ_root": "/data/occ"},
        "shards": [],
    }


def test_prediction_reads_the_voxels_on_the_branchs_grid_else_the_points_and_never_labels():
    on_grid = prediction_columns(tiny(), _manifest((0.25, 0.25, 0.5)))
    assert set(VOXELS) <= set(on_grid) and not set(on_grid) & {"points", "labels", "sky_masks"}
    assert set(POINTS) <= set(prediction_columns(tiny(), _manifest((0.5, 0.5, 0.5))))
    assert set(POINTS) <= set(prediction_columns(tiny(), _manifest((0.25, 0.25, 0.5), cap=10)))


def test_evaluation_reads_the_labels_only():
    from tacocc_eval.labels import CacheLabels

    assert not set(CacheLabels.COLUMNS) & {"points", "images", "sky_masks", *VOXELS}


def _cache(tmp_path, manifest):
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    return tmp_path


def test_a_cache_built_for_another_lidar_grid_is_refused_naming_the_rebuild(tmp_path):
    assert check_cache(_cache(tmp_path, _manifest((0.25, 0.25, 0.5))), tiny())["config"]["preset"] == "tiny"
    # a paper cache's 0.098 m voxels for the tiny model: rebuild for tiny (images match here, so only this)
    cache = _cache(tmp_path, _manifest(PRESETS["paper"].lidar_grid.voxel_size, preset="paper"))
    with pytest.raises(DataError) as err:
        check_cache(cache, tiny())
    message = str(err.value)
    assert "lidar voxels are (0.09765625, 0.09765625, 0.125) m" in message
    assert "the tiny model's lidar branch takes (0.25, 0.25, 0.5) m" in message
    assert (
        f"rebuild with tacocc-prep nuscenes --dataroot /data/nuscenes --occ-root /data/occ --preset tiny "
        f"--out {tmp_path.parent / (tmp_path.name + '-tiny')}, or train from the points with --set cached_voxels=false"
    ) in message
    assert "images" not in message and "\n" not in message
    check_cache(cache, tiny(), cached_voxels=False)  # the points path voxelizes on its own grid
    # capped voxels are not the branch's either
    with pytest.raises(DataError, match="lidar voxels average at most 10 points each"):
        check_cache(_cache(tmp_path, _manifest((0.25, 0.25, 0.5), cap=10)), tiny())
    # a model whose grid no preset builds: only the points path is offered
    odd = tiny()
    odd = replace(odd, lidar=replace(odd.lidar, num_stages=3, channels=(16, 32, 32, 32)))
    with pytest.raises(DataError, match=r"0\.125, 0\.125, 0\.5\) m over .* \(train from the points"):
        check_cache(_cache(tmp_path, _manifest((0.25, 0.25, 0.5))), odd)
