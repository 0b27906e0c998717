"""The manifest beside the shards: the config that built them, versions, counts, checksums, skips.

It is derived from the shard sidecars, so several jobs (``--num-shards M --shard-index i``) can write
their shards independently and whichever finishes the plan last writes the manifest; merging again
gives the same bytes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Collection, Dict, List, Optional

from ..errors import DataError
from ..io import write_text_atomic
from .schema import CACHE_FORMAT_VERSION
from .shards import ShardRecord, finished_shard

MANIFEST = "manifest.json"
PLAN = "plan.json"


def write_plan(cache_dir: Path, plan: dict) -> None:
    """The plan (config, versions, the ordered sample tokens of every shard) written before any shard.
    A second run against the same cache must bring the same plan."""
    cache_dir = Path(cache_dir)
    path = cache_dir / PLAN
    text = json.dumps(plan, indent=1, sort_keys=True)
    plan = json.loads(text)  # tuples become lists, as in the stored plan
    if path.is_file():
        old = json.loads(path.read_text())
        if old != plan:
            diff = sorted(k for k in set(old) | set(plan) if old.get(k) != plan.get(k))
            raise DataError(
                path, f"this cache was planned with a different {', '.join(diff)}; use a new --out or delete the cache"
            )
        return
    write_text_atomic(path, text)


def read_plan(cache_dir: Path) -> dict:
    path = Path(cache_dir) / PLAN
    if not path.is_file():
        raise DataError(path, "no plan: not a tacocc cache, or prep never started here")
    return json.loads(path.read_text())


def merge_manifest(cache_dir: Path, verify: bool = True, written: Collection[int] = ()) -> Optional[dict]:
    """Write ``manifest.json`` when every planned shard is finished; returns it, or None if some are not.
    ``verify`` re-hashes each shard, except the ``written`` ones: this process has just written and
    hashed those (their sidecar and size are still checked)."""
    cache_dir = Path(cache_dir)
    plan = read_plan(cache_dir)
    records: List[ShardRecord] = []
    for index in range(len(plan["shards"])):
        rec = finished_shard(cache_dir, index, verify=verify and index not in written)
        if rec is None:
            return None
        records.append(rec)
    skipped = [dict(s.__dict__, shard=r.index) for r in records for s in r.skipped]
    splits: Dict[str, int] = {}
    token_split = plan.get("token_split", {})
    for r in records:
        for t in r.tokens:
            sp = token_split.get(t, "?")
            splits[sp] = splits.get(sp, 0) + 1
    manifest = {
        "format_version": CACHE_FORMAT_VERSION,
        "labelset": plan["config"].get("labelset", "nuscenes"),
        "config": plan["config"],
        "versions": plan["versions"],
        "source": plan["source"],
        "counts": {
            "planned": sum(len(s) for s in plan["shards"]),
            "written": sum(r.samples for r in records),
            "skipped": len(skipped),
            "shards": len(records),
            "by_split": splits,
        },
        "shards": [
            {"file": r.file, "samples": r.samples, "bytes": r.bytes, "sha256": r.sha256} for r in records if r.samples
        ],
        "skipped": skipped,
    }
    write_text_atomic(cache_dir / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))
    return manifest


def read_manifest(cache_dir: Path) -> dict:
    """The manifest of a finished cache; a clear error for an unfinished or foreign one."""
    path = Path(cache_dir) / MANIFEST
    if not path.is_file():
        hint = (
            " (prep has not finished: rerun it to complete the missing shards)"
            if (Path(cache_dir) / PLAN).is_file()
            else ""
        )
        raise DataError(path, f"no manifest{hint}")
    manifest = json.loads(path.read_text())
    if manifest.get("format_version") != CACHE_FORMAT_VERSION:
        raise DataError(
            path,
            f"cache format {manifest.get('format_version')}, this tacocc reads {CACHE_FORMAT_VERSION}; "
            f"rebuild it: {rebuild_command(manifest, Path(cache_dir))}",
        )
    return manifest


def rebuild_command(manifest: dict, cache_dir: Path, preset: Optional[str] = None) -> str:
    """The ``tacocc-prep`` command that builds this cache again from its sources (as its manifest records
    them), for ``preset`` (default: the one it was built for), into a new folder beside it."""
    config, source = manifest.get("config", {}), manifest.get("source", {})
    labelset = manifest.get("labelset", config.get("labelset", "nuscenes"))
    preset = preset or config.get("preset") or {"semantickitti": "kitti", "occ3d": "occ3d"}.get(labelset, "tiny")
    out = (
        f"{Path(cache_dir).name}-{preset}"
        if preset != config.get("preset")
        else f"{Path(cache_dir).name}-v{CACHE_FORMAT_VERSION}"
    )
    out = str(Path(cache_dir).parent / out)
    if labelset == "semantickitti":
        args = ["semantickitti", "--kitti-root", source.get("root", "KITTI_ROOT")]
    else:
        args = ["nuscenes", "--dataroot", source.get("dataroot", "DATAROOT")]
        if "occ3d_root" in source or labelset == "occ3d":
            args += ["--occ3d-root", source.get("occ3d_root", "OCC3D_ROOT")]
        else:
            args += ["--occ-root", source.get("occ_root", "OCC_ROOT")]
    return " ".join(["tacocc-prep", *args, "--preset", preset, "--out", out])
