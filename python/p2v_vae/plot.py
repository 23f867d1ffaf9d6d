"""Loss curves of a training run: ``log.jsonl`` (+ ``val.jsonl``) -> ``loss.png``.

Training terms are drawn per step with a running mean over ``smooth`` steps (steps of different
stages differ a lot, so the raw points are drawn faintly behind); validation losses per stage
are drawn at their steps.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

TERMS = ("loss", "xyz", "sign", "empty", "kl")


def _read_jsonl(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _running_mean(y: np.ndarray, n: int) -> np.ndarray:
    c = np.cumsum(np.insert(y, 0, 0.0))
    k = np.minimum(np.arange(1, len(y) + 1), n)
    return (c[1:] - c[np.arange(1, len(y) + 1) - k]) / k


def plot_run(run: str | Path, smooth: int = 25) -> Path:
    """Writes ``run/loss.png`` and returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = Path(run)
    log, val = _read_jsonl(run / "log.jsonl"), _read_jsonl(run / "val.jsonl")
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    ax = axes[0]
    if log:
        steps = np.array([r["step"] for r in log])
        for term in TERMS:
            y = np.array([r[term] for r in log])
            (line,) = ax.plot(steps, _running_mean(y, smooth), label=term)
            ax.plot(steps, y, color=line.get_color(), alpha=0.15, linewidth=0.5)
    ax.set(xlabel="step", ylabel="training loss", yscale="log", title=f"training (running mean of {smooth})")
    ax.legend()
    ax = axes[1]
    for stage in sorted({k for r in val for k in r if k not in ("step",)}, key=str):
        pts = [(r["step"], r[stage]["loss"]) for r in val if stage in r]
        ax.plot(*zip(*pts), marker="o", label=f"{stage}" if stage == "overall" else f"stage {stage}")
    ax.set(xlabel="step", ylabel="validation loss", yscale="log", title="validation (posterior mean)")
    if val:
        ax.legend()
    fig.tight_layout()
    path = run / "loss.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
