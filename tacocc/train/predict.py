"""`tacocc-predict`: a trained run's predictions for a split, in the evaluation suite's format
(`tacocc.predictions`): labels on the label grid, the histogram of the k the fuser chose over the
sample's queries, the forward latency and the peak memory."""

from __future__ import annotations

import json
import resource
import time
from pathlib import Path
from typing import Optional

import torch

from ..cache.dataset import CacheDataset
from ..cache.manifest import read_manifest
from ..model.batch import collate
from ..model.config import TACOccConfig
from ..model.tacocc import TACOcc
from ..predictions import write_prediction
from .checkpoint import latest_checkpoint, load_checkpoint
from .columns import prediction_columns


def config_from_dict(d: dict) -> TACOccConfig:
    """Rebuild a `TACOccConfig` from its `to_dict()` form (as stored in checkpoints)."""
    return TACOccConfig.from_dict(d)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux reports KiB


def predict(
    run_dir: Path,
    cache_dir: Path,
    out_dir: Path,
    split: str = "val",
    checkpoint: Optional[Path] = None,
    device: Optional[torch.device] = None,
    show_progress: bool = True,
) -> int:
    """Write one prediction file per sample of ``split``; returns the count. Latency is the model's forward
    (after a warm-up sample); memory is CUDA's peak allocation per sample, or on CPU the process's peak
    resident set size (an upper bound, documented as such in the tables)."""
    from tqdm import tqdm

    device = device or (torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu"))
    ckpt_path = Path(checkpoint) if checkpoint else latest_checkpoint(run_dir)
    if ckpt_path is None:
        from ..errors import DataError

        raise DataError(Path(run_dir) / "checkpoints", "no checkpoint in this run")
    payload = load_checkpoint(ckpt_path)
    cfg = config_from_dict(payload["model_config"])
    model = TACOcc(cfg).to(device)
    model.load_state_dict(payload["model"])
    model.eval()
    dataset = CacheDataset(cache_dir, split=split, columns=prediction_columns(cfg, read_manifest(cache_dir)))
    out_dir = Path(out_dir)
    n = 0
    warm = False
    with torch.no_grad():
        for i in tqdm(
            range(len(dataset)), desc="predict", unit="sample", disable=not show_progress, dynamic_ncols=True
        ):
            batch = collate([dataset[i]]).to(device)
            if not warm:  # the first forward pays for allocations and lazy init; keep it out of the latency
                model(batch)
                warm = True
            if device.type == "cuda":
                torch.cuda.reset_peak_memory_stats()
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            out = model(batch)
            if device.type == "cuda":
                torch.cuda.synchronize()
            latency = (time.perf_counter() - t0) * 1000.0
            mem = torch.cuda.max_memory_allocated() / 2**20 if device.type == "cuda" else _peak_rss_mb()
            k = out.chosen_k(0)
            hist = None
            if k is not None:
                vals, counts = torch.unique(k, return_counts=True)
                hist = {int(v): int(c) for v, c in zip(vals.tolist(), counts.tolist())}
            write_prediction(
                out_dir,
                batch.tokens[0],
                out.predictions()[0].cpu().numpy(),
                hist,
                latency,
                mem,
                num_classes=cfg.head.num_classes,
            )
            n += 1
    (out_dir / ".tacocc-predict.json").write_text(  # hidden: tacocc-eval reads only <token>.npz
        json.dumps(
            {
                "run": str(run_dir),
                "checkpoint": str(ckpt_path),
                "split": split,
                "device": str(device),
                "memory": "cuda peak allocated" if device.type == "cuda" else "process peak RSS",
            },
            indent=1,
        )
    )
    return n
