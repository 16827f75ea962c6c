"""``drape train --plot --out RUN``: the training curves of a run folder as one PNG.

Reads ``RUN/log.jsonl`` (written by :func:`models.train.train`): the per-step loss and chamfer
term (raw and a running mean over ``smooth`` steps), the lr and normal-loss weight, and the
held-out CD / loose CD of the ``"kind": "eval"`` lines, all against optimiser steps.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def read_log(path: str | Path) -> tuple[list[dict], list[dict]]:
    """(train rows, eval rows) of a ``log.jsonl``; a line cut short at the end is skipped."""
    train, evals = [], []
    for line in Path(path).read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        (evals if row.get("kind") == "eval" else train).append(row)
    return train, evals


def _running_mean(v: np.ndarray, n: int) -> np.ndarray:
    """Mean of the last ``n`` values at each position (fewer at the start)."""
    if len(v) == 0 or n <= 1:
        return v
    c = np.concatenate([[0.0], np.cumsum(v)])
    end = np.arange(1, len(v) + 1)
    start = np.maximum(end - n, 0)
    return (c[end] - c[start]) / (end - start)


def plot_run(run: str | Path, png: str | Path | None = None, smooth: int = 25) -> Path:
    """Write the curves of ``run``'s log.jsonl to ``png`` (default ``run/training.png``); returns it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = Path(run)
    train, evals = read_log(run / "log.jsonl")
    if not train:
        raise SystemExit(f"drape train --plot: {run}/log.jsonl has no training steps")
    png = Path(png) if png else run / "training.png"
    steps = np.array([r["step"] for r in train], float)
    loss = np.array([r["loss"] for r in train], float)
    cd = np.array([r["cd"] for r in train], float) * 1e4
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    ax = axes[0]
    ax.plot(steps, loss, color="0.8", lw=0.6, label="loss (per step)")
    ax.plot(steps, _running_mean(loss, smooth), color="C0", label=f"loss (mean of {smooth})")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_title("training loss (weighted total)")
    ax.legend()
    ax = axes[1]
    ax.plot(steps, cd, color="0.8", lw=0.6)
    ax.plot(steps, _running_mean(cd, smooth), color="C1", label="train CD (subsampled points)")
    if evals:
        es = [r["step"] for r in evals]
        ax.plot(es, [r["cd"] for r in evals], "o-", color="C3", label="held-out CD (test frames, after FPS)")
        if any(r.get("loose_cd") is not None for r in evals):
            ax.plot(es, [r.get("loose_cd") if r.get("loose_cd") is not None else np.nan for r in evals],
                    "s--", color="C4", label="held-out loose CD")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("CD (1e-4 m^2)")
    ax.set_title("chamfer distance")
    ax.legend()
    ax = axes[2]
    ax.plot(steps, [r["lr"] for r in train], color="C2", label="lr (deformer group)")
    ax.set_xlabel("step")
    ax.set_ylabel("lr")
    ax2 = ax.twinx()
    ax2.plot(steps, [r.get("w_nml", np.nan) for r in train], color="C5", label="normal-loss weight")
    ax2.set_ylabel("normal-loss weight")
    ax.set_title("schedule")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="center right")
    fig.suptitle(f"{run.name}: {int(steps[-1])} steps")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=100)
    plt.close(fig)
    return png
