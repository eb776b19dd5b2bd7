"""The training curves of a run's log (loss, validation sign and mesh CD over samples seen)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def thousands(samples: float, _position: int | None = None) -> str:
    """A tick label of a sample count, in thousands: 400k."""
    return f"{samples / 1000:.0f}k"


LOSS_SMOOTHING = 50
"""Log rows (of 10 steps each) in the running mean drawn over the training loss."""


def plot_curves(log_path: Path, png_path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = [json.loads(line) for line in log_path.read_text().splitlines()]
    train = [r for r in rows if "loss" in r]
    val = [r for r in rows if "val_mesh_cd" in r]
    fig, (ax1, ax2, ax3) = plt.subplots(1, 3, figsize=(16, 4.2))
    seen_train, loss = [r["samples_seen"] for r in train], np.array([r["loss"] for r in train])
    ax1.plot(seen_train, loss, lw=0.4, alpha=0.5, label="per 10 steps")
    window = min(LOSS_SMOOTHING, len(loss))
    if window > 1:
        smooth = np.convolve(loss, np.ones(window) / window, mode="valid")
        ax1.plot(seen_train[window - 1:], smooth, lw=1.5, color="C1",
                 label=f"mean of {window * 10} steps")
        ax1.legend(fontsize=7)
    ax1.set(xlabel="samples seen", ylabel="training loss", yscale="log", title="training loss")
    seen = [r["samples_seen"] for r in val]
    for key, label in (("sign_abc_clean_0.02", "val-abc clean ±0.02"),
                       ("sign_abc_clean_0.005", "val-abc clean ±0.005"),
                       ("sign_procedural_clean_0.02", "organic/thin clean ±0.02"),
                       ("sign_procedural_clean_0.005", "organic/thin clean ±0.005"),
                       ("sign_abc_noise0.01_0.02", "val-abc σ0.01 ±0.02")):
        ax2.plot(seen, [r.get(key, np.nan) for r in val], "o-", ms=3, label=label)
    ax2.set(xlabel="samples seen", ylabel="sign accuracy", title="sign at fixed offsets")
    ax2.legend(fontsize=7)
    ax3.plot(seen, [r["val_mesh_cd"] for r in val], "s-", color="C3")
    ax3.set(xlabel="samples seen", ylabel="CD×100 (mesh at 64)", title="validation meshes")
    # each resumed run starts with the learning rate back at its peak: mark where it jumps
    lr = [r.get("lr", np.nan) for r in train]
    restarts = [train[i]["samples_seen"] for i in range(1, len(lr) - 1)
                if lr[i - 1] >= lr[i] < lr[i + 1]]
    for ax in (ax1, ax2, ax3):
        for i, at in enumerate(restarts):
            ax.axvline(at, color="0.6", ls=":", lw=1, label="lr restart" if i == 0 else None)
    if restarts:
        ax3.legend(fontsize=7)
    for ax in (ax1, ax2, ax3):
        ax.xaxis.set_major_formatter(thousands)
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
