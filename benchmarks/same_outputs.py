"""Check: this checkout and a baseline give the same outputs: the same synthetic world, the same prep
shards, the same tacocc-eval tables and the same per-step training losses.

    python benchmarks/same_outputs.py --baseline integ [--work DIR] [--steps 20] [--keep]

``--baseline REF`` checks the git ref out into a temporary worktree (removed afterwards); ``--baseline-dir``
takes an existing checkout instead. Both checkouts run in fresh processes of this interpreter, each with its
own tree first on ``PYTHONPATH``, on the same machine in the same run:

1. ``tacocc-prep synth`` (nuScenes layout, seed 3, 2 scenes x 3 keyframes, 3 sweeps between keyframes,
   320x180): the sha256 of every file of the world.
   The same for the SemanticKITTI layout (seed 3, 2 sequences x 2 labelled frames, image_2 at 310x94).
2. ``tacocc-prep nuscenes`` (tiny preset, 4 samples per shard) over the baseline's world, so that a
   difference is prep's own: the sha256 of every shard file. A shard holds no timestamp (its bytes are a
   function of the input and the config; the script checks this by building the baseline's cache twice),
   so the files themselves are compared. The manifests are compared as JSON; a key only one side has is
   listed, and counts as a difference unless it is ``config.preset`` (the preset a cache records).
   When the shards differ, the columns are compared one by one and the differing ones named. A cache
   format change (``CACHE_FORMAT_CHANGES``) may change the columns it lists, and those only.
3. A ``tiny`` training run of ``--steps`` steps on the baseline's cache (on each checkout's own cache when
   the two read different cache formats), logging every step with one torch thread: the loss and every
   loss term of every step, compared exactly (as logged, 17 significant digits).
4. ``tacocc-predict`` with the baseline's run writes one set of predictions; ``tacocc-eval`` of each
   checkout scores that set against the baseline's cache (or its own, as for training): the printed
   tables, compared as text.

Prints a table and exits 1 on any difference.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Dict, List, Tuple

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
from checkouts import tree_import_path  # noqa: E402

# Keys a manifest may gain without the cache changing: the preset it was built with.
NEW_MANIFEST_KEYS = {"config.preset"}
# What a cache format changed on purpose: {format: (the columns, the manifest keys)} that may differ from
# the format before it. 5: the voxels on the preset's lidar input grid, with the lidar branch's features.
CACHE_FORMAT_CHANGES = {
    5: (
        {"voxel_coords", "voxel_counts", "voxel_features", "num_voxels"},
        {
            "format_version",
            "config.voxel_range",
            "config.voxel_size",
            "config.max_points_per_voxel",
            "config.lidar.voxel_size",
            "config.lidar.max_points_per_voxel",
        },
    )
}
# The SemanticKITTI layout's world: small, as its scans are traced for visibility.
KITTI_SYNTH = ["--layout", "semantickitti", "--scenes", "2", "--frames", "2", "--seed", "3", "--image-size", "310x94"]
# Columns of log.csv that are timings, not results.
TIMING_COLUMNS = {"samples_per_s"}


def _run(src: Path, module: str, function: str, argv: List[str], log: Path) -> str:
    """``module.function(argv)`` in a fresh process with ``src`` first on the path; its stdout."""
    path = tree_import_path(src, log.parent / f"links-{hashlib.sha1(str(src).encode()).hexdigest()[:8]}")
    env = dict(os.environ, PYTHONPATH=path, OPENBLAS_NUM_THREADS="1")
    code = f"import sys; from {module} import {function}; sys.exit({function}(sys.argv[1:]))"
    r = subprocess.run([sys.executable, "-c", code, *argv], cwd=src, env=env, capture_output=True, text=True)
    log.write_text(f"$ {module}.{function} {' '.join(argv)}\n--- stdout\n{r.stdout}\n--- stderr\n{r.stderr}")
    if r.returncode != 0:
        raise SystemExit(f"same_outputs: {module}.{function} failed in {src} (rc {r.returncode}); see {log}")
    return r.stdout


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def tree_digests(root: Path, pattern: str = "**/*") -> Dict[str, str]:
    """{relative path: sha256} of every file under ``root`` matching ``pattern``."""
    return {str(p.relative_to(root)): _sha256(p) for p in sorted(root.glob(pattern)) if p.is_file()}


def _flatten(d, prefix: str = "") -> Dict[str, object]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: Dict[str, object] = {}
    for k, v in d.items():
        out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def format_changes(a: int, b: int) -> Tuple[set, set]:
    """The columns and manifest keys the cache formats after ``a`` up to ``b`` changed on purpose."""
    columns, keys = set(), set()
    for version in range(min(a, b) + 1, max(a, b) + 1):
        c, k = CACHE_FORMAT_CHANGES.get(version, (set(), set()))
        columns |= c
        keys |= k
    return columns, keys


def compare_manifests(a: dict, b: dict) -> Tuple[List[str], List[str]]:
    """(differences, allowed differences) between two manifests, as dotted keys."""
    fa, fb = _flatten(a), _flatten(b)
    _, changed = format_changes(a.get("format_version", 0), b.get("format_version", 0))
    diffs, allowed = [], []
    for key in sorted(set(fa) | set(fb)):
        if fa.get(key, "<absent>") == fb.get(key, "<absent>"):
            continue
        only_one = (key in fa) != (key in fb)
        (allowed if (only_one and key in NEW_MANIFEST_KEYS) or key in changed else diffs).append(key)
    return diffs, allowed


def column_differences(a: Path, b: Path) -> Tuple[List[str], List[str]]:
    """(columns that differ, columns alike) between the shards of two caches, every row compared."""
    import pyarrow.parquet as pq

    ta, tb = (pq.ParquetDataset(sorted(str(p) for p in c.glob("*.parquet"))).read() for c in (a, b))
    names = sorted(set(ta.column_names) | set(tb.column_names))
    differ = [
        n
        for n in names
        if n not in ta.column_names or n not in tb.column_names or ta.column(n).to_pylist() != tb.column(n).to_pylist()
    ]
    return differ, [n for n in names if n not in differ]


def read_losses(log_csv: Path) -> List[Dict[str, str]]:
    with open(log_csv, newline="") as f:
        return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in csv.DictReader(f)]


def _digest_diff(a: Dict[str, str], b: Dict[str, str]) -> List[str]:
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def check(checkouts: List[Tuple[str, Path]], work: Path, steps: int) -> List[Tuple[str, str, str, bool]]:
    """Run every stage in every checkout (the first is the baseline); rows of (stage, baseline, this, same)."""
    logs = work / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    names = [n for n, _ in checkouts]
    worlds, caches, runs = {}, {}, {}
    for i, (name, src) in enumerate(checkouts):
        world = work / f"world{i}"
        _run(
            src,
            "tacocc_prep.cli",
            "main",
            [
                "synth",
                "--out",
                str(world),
                "--scenes",
                "2",
                "--frames",
                "3",
                "--sweeps",
                "3",
                "--image-size",
                "320x180",
                "--seed",
                "3",
                "--quiet",
            ],
            logs / f"synth{i}.log",
        )
        worlds[name] = tree_digests(world)
    kitti_worlds = {}
    for i, (name, src) in enumerate(checkouts):
        world = work / f"kitti-world{i}"
        _run(
            src,
            "tacocc_prep.cli",
            "main",
            ["synth", "--out", str(world), *KITTI_SYNTH, "--quiet"],
            logs / f"ksynth{i}.log",
        )
        kitti_worlds[name] = tree_digests(world)
    base_world = work / "world0"
    for i, (name, src) in enumerate(checkouts):
        cache = work / f"cache{i}"
        _run(
            src,
            "tacocc_prep.cli",
            "main",
            [
                "nuscenes",
                "--dataroot",
                str(base_world / "nuscenes"),
                "--occ-root",
                str(base_world / "occupancy"),
                "--out",
                str(cache),
                "--preset",
                "tiny",
                "--samples-per-shard",
                "4",
                "--quiet",
            ],
            logs / f"prep{i}.log",
        )
        caches[name] = cache
    # the baseline's cache once more: shards that differ between two builds of one checkout hold a timestamp
    again = work / "cache0-again"
    _run(
        checkouts[0][1],
        "tacocc_prep.cli",
        "main",
        [
            "nuscenes",
            "--dataroot",
            str(base_world / "nuscenes"),
            "--occ-root",
            str(base_world / "occupancy"),
            "--out",
            str(again),
            "--preset",
            "tiny",
            "--samples-per-shard",
            "4",
            "--quiet",
        ],
        logs / "prep0-again.log",
    )
    base_cache = caches[names[0]]
    formats = [json.loads((caches[n] / "manifest.json").read_text())["format_version"] for n in names]
    # a checkout reads its own cache format only: then each trains and evaluates on the cache it built
    own = formats[0] != formats[1]
    for i, (name, src) in enumerate(checkouts):
        run = work / f"run{i}"
        _run(
            src,
            "tacocc.train.cli",
            "train_main",
            [
                "--config",
                "tiny",
                "--cache",
                str(caches[name] if own else base_cache),
                "--out",
                str(run),
                "--steps",
                str(steps),
                "--quiet",
                "--set",
                "threads=1",
                "log_every=1",
                f"checkpoint_every={steps}",
                "tensorboard=off",
            ],
            logs / f"train{i}.log",
        )
        runs[name] = read_losses(run / "log.csv")
    pred = work / "pred"
    _run(
        checkouts[0][1],
        "tacocc.train.cli",
        "predict_main",
        ["--run", str(work / "run0"), "--cache", str(base_cache), "--split", "val", "--out", str(pred), "--quiet"],
        logs / "predict.log",
    )
    tables = {}
    for i, (name, src) in enumerate(checkouts):
        cache = caches[name] if own else base_cache
        tables[name] = _run(
            src,
            "tacocc_eval.cli",
            "main",
            [
                "--pred",
                f"tiny={pred}",
                "--cache",
                str(cache),
                "--split",
                "val",
                "--ranges",
                "25",
                "50",
                "100",
            ],
            logs / f"eval{i}.log",
        ).replace(str(cache), "CACHE")  # the tables name the cache they read

    a, b = names
    rows = []
    d = _digest_diff(worlds[a], worlds[b])
    rows.append(
        (
            "synthetic world: sha256 of every file",
            f"{len(worlds[a])} files",
            f"{len(worlds[b])} files, {len(d)} differ" + (f" ({', '.join(d[:3])}...)" if d else ""),
            not d,
        )
    )
    d = _digest_diff(kitti_worlds[a], kitti_worlds[b])
    rows.append(
        (
            "synthetic SemanticKITTI world: sha256 of every file",
            f"{len(kitti_worlds[a])} files",
            f"{len(kitti_worlds[b])} files, {len(d)} differ" + (f" ({', '.join(d[:3])}...)" if d else ""),
            bool(kitti_worlds[a]) and not d,
        )
    )
    sa, sb = (tree_digests(caches[n], "*.parquet") for n in names)
    s2 = tree_digests(again, "*.parquet")
    rows.append(
        (
            "prep determinism: baseline built twice",
            f"{len(sa)} shards",
            f"{len(_digest_diff(sa, s2))} differ",
            not _digest_diff(sa, s2),
        )
    )
    d = _digest_diff(sa, sb)
    rows.append(
        (
            "prep shards: sha256 of each shard file",
            ", ".join(f"{k} {v[:12]}" for k, v in sa.items()),
            ", ".join(f"{k} {v[:12]}" for k, v in sb.items()),
            bool(sa) and (not d or own),
        )
    )
    if d:  # what differs, column by column (every row)
        differ, alike = column_differences(caches[a], caches[b])
        expected, _ = format_changes(*formats)
        rows.append(
            (
                f"prep shards, column by column (cache format {formats[0]} -> {formats[1]})",
                f"{len(differ) + len(alike)} columns",
                f"differ: {', '.join(differ) or 'none'} (the format change: {', '.join(sorted(expected)) or 'none'}); "
                f"{len(alike)} alike",
                set(differ) <= expected,
            )
        )
    ma, mb = (json.loads((caches[n] / "manifest.json").read_text()) for n in names)
    diffs, allowed = compare_manifests(ma, mb)
    if own and "shards" in diffs:  # the shard list holds each shard's size and sha256, compared above
        diffs.remove("shards")
        allowed.append("shards")
    rows.append(
        (
            "prep manifest (JSON keys)",
            f"{len(_flatten(ma))} keys",
            f"{len(_flatten(mb))} keys; differ: "
            f"{', '.join(diffs) or 'none'}; new (allowed): {', '.join(allowed) or 'none'}",
            not diffs,
        )
    )
    la, lb = runs[a], runs[b]
    first = next((r1["step"] for r1, r2 in zip(la, lb) if r1 != r2), None)
    rows.append(
        (
            f"training: {steps}-step tiny losses (every term, every step)" + (", each on its own cache" if own else ""),
            f"{len(la)} steps, last loss {la[-1]['loss'] if la else '-'}",
            f"{len(lb)} steps, last loss {lb[-1]['loss'] if lb else '-'}"
            + (f"; first difference at step {first}" if first else ""),
            la == lb and len(la) == steps,
        )
    )
    ta, tb = tables[a], tables[b]
    rows.append(
        (
            "tacocc-eval: printed tables (same predictions)",
            f"{len(ta.splitlines())} lines",
            f"{len(tb.splitlines())} lines, " + ("identical" if ta == tb else "different"),
            ta == tb and bool(ta.strip()),
        )
    )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", default="integ", metavar="REF", help="a git ref to compare this checkout with")
    ap.add_argument("--baseline-dir", type=Path, default=None, help="an existing checkout instead of --baseline")
    ap.add_argument(
        "--work", type=Path, default=None, help="folder for the worlds, caches and runs (default: a temporary one)"
    )
    ap.add_argument("--steps", type=int, default=20, help="training steps")
    ap.add_argument("--keep", action="store_true", help="keep --work afterwards")
    args = ap.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="tacocc-same-"))
    if work.exists() and any(work.iterdir()):
        ap.error(f"--work {work}: not empty")
    tmp = None
    if args.baseline_dir is not None:
        base = (f"baseline ({args.baseline_dir})", args.baseline_dir.resolve())
    else:
        tmp = Path(tempfile.mkdtemp(prefix="tacocc-baseline-")) / "tree"
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", "--quiet", str(tmp), args.baseline], check=True
        )
        rev = subprocess.run(
            ["git", "-C", str(tmp), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
        base = (f"{args.baseline} ({rev})", tmp)
    rev = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    dirty = subprocess.run(
        ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
    ).stdout.strip()
    this = (f"this checkout ({rev}{'+changes' if dirty else ''})", ROOT)
    try:
        rows = check([base, this], work, args.steps)
    finally:
        if tmp is not None:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tmp)], check=False)
        if not args.keep and args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    print(f"\nsame outputs: {base[0]} vs {this[0]}" + (f"; work in {work}" if args.keep or args.work else ""))
    print(f"| check | {base[0]} | {this[0]} | same |")
    print("|---|---|---|---|")
    for stage, a, b, same in rows:
        print(f"| {stage} | {a} | {b} | {'yes' if same else 'NO'} |")
    bad = [r[0] for r in rows if not r[3]]
    changed = any(r[0].startswith("prep shards, column by column") for r in rows)
    same = "all identical" + (", but for what the cache format changed on purpose (above)" if changed else "")
    print(f"\n{same}" if not bad else f"\nDIFFERENT: {'; '.join(bad)}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
