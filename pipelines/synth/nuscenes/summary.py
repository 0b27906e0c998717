"""`python -m tacocc_prep.synth.nuscenes.summary DIR`: a short summary of a synthetic nuScenes dataset."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from tacocc.classes import CLASS_NAMES


def format_summary(out: Path) -> str:
    out = Path(out)
    cfg_path = out / "synth_config.json"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{cfg_path}: not found (is {out} a finished `tacocc-prep synth` output?)")
    summary = json.loads(cfg_path.read_text())
    truths = json.loads((out / "ground_truth" / "scenes.json").read_text())
    cfg = summary["config"]
    dataroot = out / summary["dataroot"]
    lines = [
        f"synthetic nuScenes dataset at {out}",
        f"  dataroot {dataroot}  version {cfg['version']}  occupancy labels {out / summary['occ_root']}",
        f"  {cfg['scenes']} scenes x {cfg['frames']} keyframes, {cfg['sweeps']} lidar sweeps per keyframe, "
        f"6 cameras at {cfg['image_width']}x{cfg['image_height']}, seed {cfg['seed']}",
        "  splits: " + ", ".join(f"{k} {len(v)} scenes" for k, v in summary["splits"].items()),
        "  tables: " + ", ".join(f"{k} {v}" for k, v in sorted(summary["tables"].items())),
        "",
        f"  {'scene':<11}{'flavour':<9}{'lighting':<9}{'weather':<8}{'noise':>7}{'agents':>8}",
    ]
    totals = np.zeros(17, np.int64)
    for t in truths:
        lines.append(
            f"  {t['name']:<11}{t['flavour']:<9}{t['lighting']:<9}{t['weather']:<8}{t['noise_rate']:>7.3f}{t['agents']:>8}"
        )
        for f in t["frames"]:
            for c, n in f["label_counts"].items():
                totals[int(c)] += n
    lines += ["", "  occupied label voxels per class (all keyframes):"]
    row = [f"{CLASS_NAMES[c]} {totals[c]}" for c in range(1, 17)]
    for i in range(0, 16, 4):
        lines.append("    " + "  ".join(f"{r:<28}" for r in row[i : i + 4]))
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    lines.append(f"  {size / 1e6:.1f} MB on disk")
    return "\n".join(lines)


def main() -> int:
    if len(sys.argv) != 2:
        print("usage: python -m tacocc_prep.synth.nuscenes.summary DIR", file=sys.stderr)
        return 2
    out = Path(sys.argv[1])
    if (out / "semantickitti_synth.json").is_file() and not (out / "synth_config.json").is_file():
        print(
            f"error: {out} is the SemanticKITTI layout: python -m tacocc_prep.synth.semantickitti.summary {out}",
            file=sys.stderr,
        )
        return 1
    try:
        print(format_summary(out))
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
