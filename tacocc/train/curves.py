"""The training curve of a run (from its log.csv) as a PNG."""

from __future__ import annotations

import csv
from pathlib import Path


def save_training_curve(log_csv: Path, out_png: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(log_csv) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{log_csv}: no rows")
    steps = [int(r["step"]) for r in rows]
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=120)
    for key, style in (("loss", "-"), ("ce", "--"), ("lovasz", ":"), ("pc", "-.")):
        vals = [float(r[key]) if r.get(key) not in (None, "") else None for r in rows]
        if any(v is not None for v in vals):
            ax.plot(
                [s for s, v in zip(steps, vals) if v is not None], [v for v in vals if v is not None], style, label=key
            )
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(f"training: {Path(log_csv).parent.name}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png)
    plt.close(fig)
    return out_png
