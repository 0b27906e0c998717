"""`tacocc-submit`: SemanticKITTI SSC test-set submission files from a prediction folder.

The official format (the SemanticKITTI benchmark, semantic scene completion): for every test frame,
``sequences/XX/predictions/NNNNNN.label``: 256 * 256 * 32 little-endian uint16 raw label ids (the 20 SSC
classes sent back through ``learning_map_inv``: 0 empty, 10 car, ..., 81 traffic-sign), voxel (i, j, k)
at flat index (i * 256 + j) * 32 + k, the same layout as the ``voxels/*.label`` files. The server takes a
zip holding that ``sequences/`` folder. Prediction files are tacocc's ``<token>.npz`` with tokens
``XX_NNNNNN`` (what ``tacocc-prep semantickitti`` and ``tacocc-predict`` produce).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import zipfile
from pathlib import Path
from typing import List, Optional, Sequence

from tqdm import tqdm

from tacocc import semantickitti as kitti
from tacocc.cli_options import add_output_options, formatter, output_mode
from tacocc.errors import DataError
from tacocc.labelsets import SEMANTICKITTI
from tacocc.predictions import SUFFIX, read_prediction


def expected_frames(root: Path, sequences: Sequence[str]) -> List[str]:
    """Tokens of the frames the benchmark scores: every ``voxels/NNNNNN.bin`` of the sequences."""
    tokens = []
    for seq in sequences:
        vox = Path(root) / "sequences" / seq / "voxels"
        if not vox.is_dir():
            raise DataError(vox, f"sequence {seq}: no voxels/ folder")
        tokens += [kitti.frame_token(seq, int(p.stem)) for p in sorted(vox.glob("*.bin")) if p.stem.isdigit()]
    return tokens


def write_submission(
    pred_dir: Path, out_dir: Path, tokens: Optional[Sequence[str]] = None, show_progress: bool = False
) -> List[Path]:
    """Write ``out_dir/sequences/XX/predictions/NNNNNN.label`` for ``tokens`` (default: every prediction
    file in ``pred_dir``); each prediction is validated on the SSC grid first. Returns the files written."""
    pred_dir, out_dir = Path(pred_dir), Path(out_dir)
    if tokens is None:
        tokens = sorted(p.name[: -len(SUFFIX)] for p in pred_dir.glob(f"*{SUFFIX}") if not p.name.startswith("."))
    if not tokens:
        raise DataError(pred_dir, f"no {SUFFIX} prediction files")
    missing = [t for t in tokens if not (pred_dir / f"{t}{SUFFIX}").is_file()]
    if missing:
        raise DataError(
            pred_dir, f"{len(missing)} of {len(tokens)} frames have no prediction, e.g. {', '.join(missing[:5])}"
        )
    grid = SEMANTICKITTI.grid
    written = []
    for token in tqdm(tokens, desc="submission", unit="frame", disable=not show_progress):
        try:
            seq, frame = kitti.split_token(token)
        except ValueError as exc:
            raise DataError(pred_dir / f"{token}{SUFFIX}", str(exc)) from None
        pred = read_prediction(pred_dir / f"{token}{SUFFIX}", grid, kitti.NUM_CLASSES)
        path = out_dir / "sequences" / seq / "predictions" / f"{frame:06d}.label"
        kitti.write_raw_label(path, kitti.labels_to_raw(pred.labels))
        written.append(path)
    return written


def zip_submission(out_dir: Path) -> Path:
    """``out_dir.zip`` holding ``sequences/`` at its top level, as the benchmark server expects."""
    out_dir = Path(out_dir)
    target = out_dir.with_suffix(".zip")
    tmp = target.with_name(f".{target.name}.tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for path in sorted((out_dir / "sequences").rglob("*.label")):
            zf.write(path, path.relative_to(out_dir).as_posix())
    shutil.move(str(tmp), target)
    return target


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="tacocc-submit", description=__doc__, formatter_class=formatter(raw_description=True)
    )
    p.add_argument(
        "--pred", type=Path, required=True, help="folder of <XX_NNNNNN>.npz predictions (tacocc-predict --out)"
    )
    p.add_argument("--out", type=Path, required=True, help="submission folder (gets sequences/XX/predictions/)")
    p.add_argument(
        "--kitti-root",
        type=Path,
        default=None,
        help="check that every test frame (sequences/XX/voxels/*.bin) has a prediction, and write exactly those",
    )
    p.add_argument(
        "--sequences",
        nargs="+",
        default=list(kitti.DEFAULT_SPLITS["test"]),
        metavar="XX",
        help="with --kitti-root: the sequences to cover (default: the test set, 11-21)",
    )
    p.add_argument("--zip", action="store_true", help="also write <out>.zip for the benchmark server")
    add_output_options(p)
    return p


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    progress, report = output_mode(args)
    try:
        tokens = expected_frames(args.kitti_root, args.sequences) if args.kitti_root is not None else None
        written = write_submission(args.pred, args.out, tokens, show_progress=progress)
        archive = zip_submission(args.out) if args.zip else None
    except DataError as exc:
        print(f"tacocc-submit: error: {exc}", file=sys.stderr)
        return 1
    if report:
        print(
            f"wrote {len(written)} prediction files under {args.out / 'sequences'}"
            + (f" and {archive}" if archive else "")
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
