"""The small steps: which files are used, the repeated-return rule, thinning, the ground height field."""

from __future__ import annotations

import numpy as np

from tacocc_prep.labels.aggregate import repeated_cells, select_frames, thin
from tacocc_prep.labels.ground import below_ground, ground_fill, ground_heights
from tacocc_prep.labels.scene_reader import LidarFrame


def _frames(pattern: str):
    eye = np.eye(4)
    return [LidarFrame("", str(i), i, 0, "", c == "K", eye, eye) for i, c in enumerate(pattern)]


def test_select_frames_spreads_the_sweeps_between_keyframes():
    frames = _frames("KsssssssssKsssK")  # 9 sweeps, then 3
    assert select_frames(frames, None) == list(range(15))
    assert select_frames(frames, 0) == [0, 10, 14]
    assert select_frames(frames, 1) == [0, 5, 10, 12, 14]
    assert select_frames(frames, 3) == [0, 1, 5, 9, 10, 11, 12, 13, 14]
    assert select_frames(frames, 20) == list(range(15))


def test_a_cell_must_be_hit_by_two_files():
    pts = np.array([[0.05, 0.05, 0.05], [0.15, 0.1, 0.1], [1.05, 0, 0], [1.1, 0.1, 0.1], [3.0, 3.0, 3.0]])
    frame = np.array([0, 1, 2, 2, 3])  # cell (0,0,0) seen by files 0 and 1; cell (5,0,0) twice by file 2 only
    np.testing.assert_array_equal(repeated_cells(pts, frame, 0.2, 2), [True, True, False, False, False])
    assert repeated_cells(pts, frame, 0.2, 1).all()


def test_thin_keeps_one_mean_point_per_cell():
    pts = np.array([[0.0, 0.0, 0.0], [0.1, 0.1, 0.1], [1.0, 1.0, 1.0]])
    out, extra = thin(pts, 0.5, np.array([7, 8, 9]))
    np.testing.assert_allclose(out, [[0.05, 0.05, 0.05], [1.0, 1.0, 1.0]])
    assert extra.tolist() == [7, 9]


def test_ground_heights_fill_and_the_cut_below_it():
    # three flat cells of a 4 x 2 grid of 1 m cells: heights 0.0 (2 points: median of 0.0, 0.2 -> 0.2), 1.0, 2.0
    pts = np.array([[0.5, 0.5, 0.0], [0.5, 0.6, 0.2], [2.5, 0.5, 1.0], [3.5, 1.5, 2.0], [1.5, 1.5, 9.0]])
    cls = np.array([11, 11, 14, 13, 15], np.uint8)  # the last is a wall: not ground
    median, lowest, ground = ground_heights(pts, cls, np.array([0.0, 0.0]), np.array([4.0, 2.0]), 1.0)
    assert np.isnan(median).sum() == 5 and median[0, 0] == 0.2 and lowest[0, 0] == 0.0
    assert ground[0, 0] == 11 and ground[2, 0] == 14 and ground[3, 1] == 13
    fill, fill_cls = ground_fill(median, ground, np.array([0.0, 0.0]), 1.0, radius=1.0)
    # within 1 m of a seen cell: (1,0) next to (0,0) and (2,0); (0,1) above (0,0); (2,1) above (2,0) and left of (3,1); (1,1) is 1.41 m away
    cells = sorted({(int(x), int(y)) for x, y in fill[:, :2]})
    assert cells == [(0, 1), (1, 0), (2, 1), (3, 0)] and len(fill) == 4 * 4
    z = {(int(x), int(y)): h for (x, y, h) in fill}
    assert z[(0, 1)] == 0.2 and z[(3, 0)] in (1.0, 2.0)
    assert set(fill_cls[fill[:, 0] < 1].tolist()) == {11}
    probe = np.array([[0.5, 0.5, -0.05], [0.5, 0.5, -0.2], [0.5, 1.5, -0.2], [0.5, 1.5, -0.05], [2.5, 0.5, 0.85]])
    # (0, 1) saw no ground: its nearest seen cell, (0, 0), gives the height
    cut = below_ground(probe, lowest, np.array([0.0, 0.0]), 1.0, margin=0.1)
    assert cut.tolist() == [False, True, True, False, True]
