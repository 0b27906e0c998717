"""The presets: one place for the model, the images prep writes and training's defaults."""

from __future__ import annotations

import json

import pytest

from tacocc.model.config import ABLATIONS, TACOccConfig
from tacocc.presets import PRESETS, apply_run_overrides, model_config, preset_by_name, train_config
from tacocc.train.config import TrainConfig


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_model_reads_the_presets_image_size_and_labels(name):
    p = PRESETS[name]
    cfg = p.model()
    assert tuple(cfg.image.image_size) == p.image_hw
    assert cfg.labelset == p.labelset
    assert cfg.name == name


def test_image_sizes_are_height_by_width():
    # worked out from the paper (896 x 1600 after cropping nuScenes' 900 rows) and the CPU sizes
    assert PRESETS["paper"].image_hw == (896, 1600)
    assert PRESETS["tiny"].image_hw == (144, 256)
    assert PRESETS["kitti"].image_hw == (112, 384)
    assert PRESETS["kitti-paper"].image_hw == (352, 1216)


def test_prep_derives_its_config_from_the_preset():
    from tacocc_prep.prep_config import for_preset

    for name, p in PRESETS.items():
        cfg = for_preset(name)
        assert (cfg.image_height, cfg.image_width) == p.image_hw
        assert cfg.samples_per_shard == p.samples_per_shard
        assert cfg.labelset == p.labelset
        assert cfg.preset == name
    assert for_preset("kitti").lidar.nsweeps == 1 and for_preset("tiny").lidar.nsweeps == 10
    assert for_preset("occ3d").lidar.pc_range != for_preset("tiny").lidar.pc_range


def test_presets_train_defaults():
    assert train_config("paper").lr == 1e-4 and train_config("kitti-paper").lr == 1e-4
    assert train_config("tiny/fix_k") == TrainConfig()
    assert preset_by_name("kitti/l_pc").name == "kitti"
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        preset_by_name("huge")


@pytest.mark.parametrize("name", sorted(PRESETS) + [f"tiny/{a}" for a in ABLATIONS] + ["paper/base", "kitti/l_pc"])
def test_from_dict_inverts_to_dict_through_json(name):
    cfg = model_config(name)
    back = TACOccConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    assert isinstance(back.image.image_size, tuple) and isinstance(back.fuser.k_candidates, tuple)


def test_from_dict_fills_fields_an_older_checkpoint_lacks_and_rejects_unknown_ones():
    d = model_config("tiny").to_dict()
    del d["rendering_preset"]
    assert TACOccConfig.from_dict(d).rendering_preset == "tiny"
    d["colour"] = 1
    with pytest.raises(ValueError, match="unknown fields colour"):
        TACOccConfig.from_dict(d)


def test_rendering_rows_take_the_size_from_a_field_not_the_name():
    from dataclasses import replace

    from tacocc.model.rendering import paper_rendering, tiny_rendering

    assert model_config("tiny/l_pc").rendering == tiny_rendering()
    # a paper-size config under any name gets the paper module; the old code looked for "paper" in the name
    big = replace(model_config("paper"), name="big", rendering=None)
    assert ABLATIONS["l_rgb"](big).rendering == replace(paper_rendering(), pc=False)
    assert model_config("kitti/l_pc").rendering == tiny_rendering()


def test_set_reaches_model_and_training_fields():
    model, train = apply_run_overrides(
        model_config("tiny"),
        train_config("tiny"),
        [
            "lr=1e-3",
            "head.max_refine=8192",
            "fuser.k_candidates=1,2",
            "loss.scal=true",
            "image.backbone_weights=w.pth",
            "steps=7",
        ],
    )
    assert train.lr == 1e-3 and train.steps == 7
    assert model.head.max_refine == 8192 and model.fuser.k_candidates == (1, 2) and model.loss.scal is True
    assert model.image.backbone_weights == "w.pth"
    assert model_config("tiny").head.max_refine == 4096  # untouched preset
    with pytest.raises(ValueError, match="'max_refin' is not one of"):
        apply_run_overrides(model_config("tiny"), train_config("tiny"), ["head.max_refin=1"])
    with pytest.raises(ValueError, match="is a group of fields"):
        apply_run_overrides(model_config("tiny"), train_config("tiny"), ["head=1"])
    with pytest.raises(ValueError, match="is not a int"):
        apply_run_overrides(model_config("tiny"), train_config("tiny"), ["head.max_refine=many"])
    with pytest.raises(ValueError, match="must match"):  # the config's own checks still run
        apply_run_overrides(model_config("tiny"), train_config("tiny"), ["lidar.out_shape=10,10,2"])


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_the_lidar_grid_prep_voxelizes_on_is_the_lidar_branchs_input_grid(name):
    from tacocc_prep.prep_config import for_preset

    assert PRESETS[name].lidar_grid == model_config(name).lidar.input_grid
    prep = for_preset(name)
    assert prep.voxel_grid == PRESETS[name].lidar_grid and prep.max_points_per_voxel is None


def test_lidar_grids_worked_out_by_hand():
    # tiny: 100 x 100 x 8 out, 2 stages (z halved once): 400 x 400 x 16 over 100 x 100 x 8 m
    assert PRESETS["tiny"].lidar_grid.shape == (400, 400, 16)
    # paper: 128 x 128 x 16 out, 3 stages (z halved twice): 1024 x 1024 x 64 -> 0.09765625 m, 0.125 m
    assert PRESETS["paper"].lidar_grid.voxel_size == (0.09765625, 0.09765625, 0.125)
    # Occ3D: the ego frame's 80 x 80 x 6.4 m at 400 x 400 x 16
    assert PRESETS["occ3d"].lidar_grid.pc_range == (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
    assert PRESETS["occ3d"].lidar_grid.shape == (400, 400, 16)
    # a tiny prep with Occ3D labels voxelizes on the occ3d preset's grid, the model that reads them
    from tacocc_prep.prep_config import for_preset, occ3d

    assert occ3d(for_preset("tiny")).voxel_grid == PRESETS["occ3d"].lidar_grid
