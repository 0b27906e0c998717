"""Writing and verifying one Parquet shard.

A shard ``shard-00012.parquet`` is written under a temporary name and renamed; then its sidecar
``shard-00012.json`` (sample tokens, skipped samples, byte size, sha256) is written the same way. A shard
counts as finished only when its sidecar exists and the file's checksum matches it, so a run killed at
any moment leaves nothing a reader would accept: at worst a temporary file, or a Parquet file without a
sidecar, both of which a rerun replaces.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import DataError
from ..io import write_bytes_atomic, write_text_atomic
from .schema import CACHE_FORMAT_VERSION, SCHEMA

COMPRESSION = "zstd"
# JPEG and PNG bytes are entropy-coded already: zstd saves a few percent on them (their headers) and
# spends several ms per MB (a paper keyframe's images are 2.4 MB), so those columns are stored as they are.
UNCOMPRESSED_COLUMNS = ("images", "sky_masks")
# Dictionary encoding pays only for short repeated strings; on the binary blobs (points, images) it only
# hashes megabytes per row before falling back to plain encoding.
DICTIONARY_COLUMNS = ("sample_token", "scene_token", "scene_name", "split", "labelset", "camera_names", "target_scene")


def shard_name(index: int) -> str:
    return f"shard-{index:05d}"


@dataclass
class Skipped:
    token: str
    file: str
    reason: str


@dataclass
class ShardRecord:
    """The sidecar of a finished shard."""

    index: int
    file: str
    samples: int
    tokens: List[str]
    bytes: int
    sha256: str
    skipped: List[Skipped] = field(default_factory=list)
    format_version: int = CACHE_FORMAT_VERSION

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1, sort_keys=True)

    @staticmethod
    def from_json(text: str) -> "ShardRecord":
        d = json.loads(text)
        d["skipped"] = [Skipped(**s) for s in d.get("skipped", [])]
        return ShardRecord(**d)


def file_sha256(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def write_shard(
    cache_dir: Path, index: int, rows: Sequence[Dict[str, object]], skipped: Sequence[Skipped], row_group_size: int
) -> ShardRecord:
    """Write rows (dicts keyed by schema column) as one zstd Parquet shard (the JPEG and PNG columns
    stored as they are) plus its sidecar, atomically."""
    cache_dir = Path(cache_dir)
    name = shard_name(index)
    table = pa.Table.from_pylist(list(rows), schema=SCHEMA)
    final = cache_dir / f"{name}.parquet"
    # Encoded in memory and hashed there (the rows are in memory already): one pass to disk, no read-back.
    sink = pa.BufferOutputStream()
    compression = {f.name: "none" if f.name in UNCOMPRESSED_COLUMNS else COMPRESSION for f in SCHEMA}
    pq.write_table(
        table,
        sink,
        compression=compression,
        row_group_size=max(1, row_group_size),
        write_statistics=False,
        use_dictionary=list(DICTIONARY_COLUMNS),
    )
    data = sink.getvalue()
    write_bytes_atomic(final, data)
    record = ShardRecord(
        index,
        final.name,
        len(rows),
        [str(r["sample_token"]) for r in rows],
        data.size,
        hashlib.sha256(data).hexdigest(),
        list(skipped),
    )
    write_text_atomic(cache_dir / f"{name}.json", record.to_json())
    return record


def finished_shard(cache_dir: Path, index: int, verify: bool = True) -> Optional[ShardRecord]:
    """The sidecar of shard ``index`` when the shard is complete (and, with ``verify``, its bytes
    match the recorded checksum); None when it must be (re)written."""
    cache_dir = Path(cache_dir)
    side = cache_dir / f"{shard_name(index)}.json"
    if not side.is_file():
        return None
    try:
        record = ShardRecord.from_json(side.read_text())
    except (ValueError, TypeError, KeyError):
        return None
    path = cache_dir / record.file
    if record.format_version != CACHE_FORMAT_VERSION:
        return None
    if record.samples == 0:
        return record if not path.exists() or path.stat().st_size == record.bytes else None
    if not path.is_file() or path.stat().st_size != record.bytes:
        return None
    if verify and file_sha256(path) != record.sha256:
        return None
    return record


def write_empty_shard(cache_dir: Path, index: int, skipped: Sequence[Skipped]) -> ShardRecord:
    """A shard whose samples were all skipped: only a sidecar, so a rerun does not retry it."""
    record = ShardRecord(index, f"{shard_name(index)}.parquet", 0, [], 0, "", list(skipped))
    write_text_atomic(Path(cache_dir) / f"{shard_name(index)}.json", record.to_json())
    return record


def open_shard(path: Path) -> pq.ParquetFile:
    """Open a shard for reading, checking its format version; errors name the file."""
    try:
        pf = pq.ParquetFile(path)
    except Exception as exc:  # pyarrow raises ArrowInvalid / OSError for a corrupt file
        raise DataError(path, f"not a readable Parquet shard ({exc})") from None
    meta = pf.schema_arrow.metadata or {}
    version = meta.get(b"tacocc_cache_format")
    if version != str(CACHE_FORMAT_VERSION).encode():
        raise DataError(
            path, f"cache format {version!r}, this tacocc reads format {CACHE_FORMAT_VERSION}; rebuild the cache"
        )
    return pf
