"""`python -m tacocc_prep.synth.semantickitti.summary DIR`: a short summary of a synthetic SemanticKITTI dataset."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from tacocc.semantickitti import class_names, remap_lut

from .write import CONFIG_FILE


def format_summary(out: Path) -> str:
    out = Path(out)
    cfg_path = out / CONFIG_FILE
    if not cfg_path.is_file():
        raise FileNotFoundError(
            f"{cfg_path}: not found (is {out} a finished `tacocc-prep synth --layout semantickitti` output?)"
        )
    summary = json.loads(cfg_path.read_text())
    cfg = summary["config"]
    root, truth_root = out / summary["root"], out / summary["ground_truth"]
    lines = [
        f"synthetic SemanticKITTI dataset at {out}",
        f"  root {root}  hidden truth {truth_root}",
        f"  {cfg['scenes']} sequences x {cfg['frames']} labelled frames ({summary['scans_per_sequence']} velodyne scans "
        f"at 10 Hz, every {summary['labelled_every']}th labelled), image_2 at {cfg['image_width']}x{cfg['image_height']}, "
        f"HDL-64E at {cfg['azimuth_step_deg']} deg, seed {cfg['seed']}",
        "  splits: " + ", ".join(f"{k} {' '.join(summary['splits'][k]) or '-'}" for k in ("train", "val", "test")),
        "",
        f"  {'seq':<5}{'split':<7}{'flavour':<9}{'lighting':<9}{'weather':<8}{'noise':>7}{'agents':>8}{'invalid':>9}{'occluded':>10}",
    ]
    lut = remap_lut()
    totals = np.zeros(20, np.int64)
    for seq in sorted(p.name for p in (truth_root / "sequences").iterdir()):
        t = json.loads((truth_root / "sequences" / seq / "truth.json").read_text())
        n = max(1, len(t["frames"]))
        inv = sum(f["invalid"] for f in t["frames"]) / n / 2**21
        occ = sum(f["occluded"] for f in t["frames"]) / n / 2**21
        lines.append(
            f"  {seq:<5}{t['split']:<7}{t['flavour']:<9}{t['lighting']:<9}{t['weather']:<8}{t['noise_rate']:>7.3f}"
            f"{t['agents']:>8}{inv:>9.1%}{occ:>10.1%}"
        )
        for f in t["frames"]:
            for raw, c in f["label_counts"].items():
                cls = int(lut[int(raw)])
                if 0 < cls < 20:
                    totals[cls] += c
    names = class_names()
    lines += ["", "  occupied label voxels per SSC class (all labelled frames, test sequences included):"]
    row = [f"{names[c]} {totals[c]}" for c in range(1, 20)]
    for i in range(0, 19, 4):
        lines.append("    " + "  ".join(f"{r:<24}" for r in row[i : i + 4]))
    size = sum(p.stat().st_size for d in (root, truth_root) for p in d.rglob("*") if p.is_file())
    lines.append(f"  {size / 1e6:.1f} MB on disk")
    return "\n".join(lines)


def main() -> int:
    if len(sys.argv) != 2:
        print("usage: python -m tacocc_prep.synth.semantickitti.summary DIR", file=sys.stderr)
        return 2
    try:
        print(format_summary(Path(sys.argv[1])))
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
