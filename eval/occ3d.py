"""Occ3D-nuScenes ground truth for ``tacocc-eval --occ3d-root``, scored as the challenge scores it.

The challenge's ``Metric_mIoU`` (CVPR2023-3D-Occupancy-Prediction, ``occ_metrics.py``): for every sample
take the voxels of the chosen mask (``mask_camera`` for the leaderboard), add their (label, prediction)
pairs to one 18 x 18 confusion matrix over the whole split, then per class ``TP / (TP + FP + FN)`` and
mIoU = ``nanmean`` over classes 0..16 (others and the 16 nuScenes classes; free, 17, is left out of the
mean; a class with no voxel in labels or predictions is 0 / 0 = NaN and skipped). Geometry IoU is
occupied (0..16) against free (17) on the same voxels, as mmdet3d's ``OccMetric`` computes it.

This source gives the evaluation labels in tacocc's ``occ3d`` order (free 0 .. others 17, `tacocc.occ3d`)
with every voxel outside the mask set to 255 (ignored); the streaming evaluation then builds exactly
that confusion matrix, rows and columns permuted, and its mean over classes 1..17 with undefined ones
skipped is the challenge's mean over 0..16 (tests/eval/test_eval_occ3d.py checks it against a literal
transcription of ``Metric_mIoU`` on hand-counted cases).
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from tacocc.errors import DataError
from tacocc.labelsets import IGNORE
from tacocc.occ3d import (
    MASKS,
    Occ3DFrame,
    from_challenge,
    labels_path,
    read_annotations,
    read_labels,
    resolve_root,
    scan_gts,
)

from .labels import ALL_SCENES, keyframes

PathLike = Union[str, Path]


def masked_labels(frame: Occ3DFrame, mask: str) -> np.ndarray:
    """(200, 200, 16) uint8 labels in tacocc's ``occ3d`` order, 255 outside ``mask`` (camera, lidar, none)."""
    labels = from_challenge(frame.semantics)
    keep = frame.mask(mask)
    if keep is not None:
        labels = np.where(keep, labels, np.uint8(IGNORE))
    return labels


class Occ3DLabels:
    """The ``labels.npz`` files of one split of an Occ3D-nuScenes release, restricted to ``mask``.

    The split's scenes come from ``annotations.json`` (``<split>_split``; samples in its time order), or,
    with ``dataroot`` and ``version``, from the nuScenes tables and ``splits.json`` (as ``--occ-root``
    does); ``all`` takes every scene under ``gts/``. Every label file is checked to exist before the run.
    """

    def __init__(
        self,
        root: PathLike,
        split: str,
        mask: str = "camera",
        dataroot: Optional[PathLike] = None,
        version: Optional[str] = None,
    ):
        if mask not in MASKS:
            raise ValueError(f"mask must be one of {', '.join(MASKS)}, got {mask!r}")
        self.root = resolve_root(root)
        self.mask = mask
        rows = self._samples(split, dataroot, version)
        self._tokens = [t for t, _ in rows]
        self._scene = dict(rows)
        missing = [t for t in self._tokens if not self.label_file(t).is_file()]
        if missing:  # fail before a long run, not at the first missing file
            raise DataError(
                self.label_file(missing[0]),
                f"no Occ3D labels for this sample ({len(missing)} of "
                f"{len(self._tokens)} samples of split {split!r} have none)",
                missing[0],
            )
        self.description = (
            f"Occ3D-nuScenes labels {self.root} (split {split}, {len(self._tokens)} samples, mask {mask})"
        )

    def _samples(self, split: str, dataroot: Optional[PathLike], version: Optional[str]) -> List[Tuple[str, str]]:
        if dataroot is not None:
            return [(token, scene) for token, scene, _ in keyframes(dataroot, version, split)]
        ann = read_annotations(self.root)
        on_disk = scan_gts(self.root)
        listed: Dict[str, List[str]] = ann["scenes"] if ann else {}
        if split == ALL_SCENES:
            scenes = list(listed) + [s for s in on_disk if s not in listed]
        elif ann is not None and split in ann["splits"]:
            scenes = list(ann["splits"][split])
        else:
            where = self.root / "annotations.json"
            have = sorted(ann["splits"]) if ann else []
            raise DataError(
                where,
                f"no scene list for split {split!r} ({'it lists ' + ', '.join(have) if ann else 'no such file'}); "
                "use --split all, or --dataroot and --version to take the split from splits.json",
            )
        rows = []
        for scene in scenes:
            tokens = listed.get(scene) or on_disk.get(scene, [])
            if not tokens:
                raise DataError(self.root / "gts" / scene, f"split {split!r} lists scene {scene}, which has no samples")
            rows += [(t, scene) for t in tokens]
        if not rows:
            raise DataError(self.root / "gts", f"split {split!r} has no samples")
        return rows

    def tokens(self) -> Sequence[str]:
        return list(self._tokens)

    def label_file(self, token: str) -> Path:
        return labels_path(self.root, self._scene[token], token)

    def frame(self, token: str) -> Occ3DFrame:
        """The sample's semantics and both masks, as stored (the challenge's indices)."""
        return read_labels(self.label_file(token), token)

    def labels(self, token: str) -> np.ndarray:
        return masked_labels(self.frame(token), self.mask)

    def unmasked(self, token: str) -> Tuple[np.ndarray, Optional[np.ndarray]]:
        """Labels in tacocc's order over every voxel, and the mask the evaluation applies (None: all)."""
        frame = self.frame(token)
        return from_challenge(frame.semantics), frame.mask(self.mask)

    def scene(self, token: str) -> str:
        return self._scene[token]
