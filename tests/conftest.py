"""Shared fixtures: one small synthetic dataset per test session, generated through the real CLI."""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

SYNTH_ARGS = [
    "--scenes",
    "2",
    "--frames",
    "3",
    "--sweeps",
    "3",
    "--image-size",
    "320x180",
    "--seed",
    "7",
    "--occ3d",
    "--quiet",
]


@pytest.fixture(scope="session")
def synth_dir(tmp_path_factory) -> Path:
    """A finished `tacocc-prep synth` output: 2 scenes (large- and small-target) x 3 keyframes, with
    Occ3D-nuScenes labels under occ3d/."""
    from tacocc_prep.cli import main

    out = tmp_path_factory.mktemp("synth") / "data"
    assert main(["synth", "--out", str(out), *SYNTH_ARGS]) == 0
    return out


@pytest.fixture(scope="session")
def nusc(synth_dir):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version="v1.0-trainval", dataroot=str(synth_dir / "nuscenes"), verbose=False)


@pytest.fixture(scope="session")
def keyframe_tokens(nusc) -> list:
    """The synthetic world's keyframe tokens, scene by scene in time order."""
    out = []
    for scene in nusc.scene:
        token = scene["first_sample_token"]
        while token:
            out.append(token)
            token = nusc.get("sample", token)["next"]
    return out


@pytest.fixture(scope="session")
def synth_cache(synth_dir, tmp_path_factory) -> Path:
    """`tacocc-prep nuscenes` over `synth_dir` (tiny preset, 4 samples per shard): 6 samples, 2 shards."""
    from tacocc_prep.cli import main

    out = tmp_path_factory.mktemp("cache") / "c"
    args = [
        "nuscenes",
        "--dataroot",
        str(synth_dir / "nuscenes"),
        "--occ-root",
        str(synth_dir / "occupancy"),
        "--out",
        str(out),
        "--quiet",
        "--samples-per-shard",
        "4",
    ]
    assert main(args) == 0
    return out


@pytest.fixture(scope="session")
def occ3d_cache(synth_dir, tmp_path_factory) -> Path:
    """`tacocc-prep nuscenes --occ3d-root` over `synth_dir` (tiny preset, 4 samples per shard): 6 samples."""
    from tacocc_prep.cli import main

    out = tmp_path_factory.mktemp("occ3d_cache") / "c"
    args = [
        "nuscenes",
        "--dataroot",
        str(synth_dir / "nuscenes"),
        "--occ3d-root",
        str(synth_dir / "occ3d"),
        "--out",
        str(out),
        "--quiet",
        "--samples-per-shard",
        "4",
    ]
    assert main(args) == 0
    return out


# Tests that read the session's synthetic world or caches are `slow` (make test-fast leaves them out):
# building them is most of a full run's time. Modules that build their own data mark themselves.
_DATA_FIXTURES = {"synth_dir", "nusc", "keyframe_tokens", "synth_cache", "occ3d_cache"}
# modules whose own fixtures build a synthetic world (nuScenes or SemanticKITTI layout) or a cache
_DATA_MODULES = {
    "test_semantickitti_write.py",
    "test_nuscenes_tables.py",
    "test_prep_semantickitti.py",
    "test_kitti_end_to_end.py",
    "test_nuscenes_write.py",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if _DATA_FIXTURES & set(getattr(item, "fixturenames", ())) or item.path.name in _DATA_MODULES:
            item.add_marker(pytest.mark.slow)
