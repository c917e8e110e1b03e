"""Figures: training curves, the paper's box plots, trajectory pictures (matplotlib, Agg)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def _finish(fig: Any, path: Path, title: str) -> None:
    """Title, layout, save to ``path`` (folders created) and free the figure."""
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_training_curves(history: Sequence[dict[str, Any]], path: Path, title: str = "") -> None:
    """Loss and validation loss (log), and 𝒜_δ of every layer, per epoch; DAgger rounds marked."""
    epochs = [h["epoch"] for h in history]
    fig, (ax_loss, ax_diss) = plt.subplots(1, 2, figsize=(10, 3.8))
    ax_loss.semilogy(epochs, [h["train_loss"] for h in history], label="train MSE")
    ax_loss.semilogy(epochs, [h["val_loss"] for h in history], label="validation MSE")
    layers = len(history[0]["diss"])
    for i in range(layers):
        ax_diss.semilogy(epochs, [h["diss"][i] for h in history], label=rf"$\mathcal{{A}}_\delta$ layer {i}")
    ax_diss.axhline(1.0, color="k", lw=0.8, ls="--", label="δISS threshold")
    for h in history:
        if "dagger_added" in h:
            for ax in (ax_loss, ax_diss):
                ax.axvline(h["epoch"], color="grey", lw=0.6, ls=":")
    ax_loss.set_xlabel("epoch")
    ax_diss.set_xlabel("epoch")
    ax_loss.set_title("imitation loss (dotted: DAgger rounds)")
    ax_diss.set_title(r"δISS constant $\mathcal{A}_\delta$ per layer")
    ax_loss.legend()
    ax_diss.legend()
    _finish(fig, path, title)


_COLOURS = {"expert": "#4d4d4d"}
_PALETTE = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"]

_LABELS = {
    "flocking_error": ("flocking error J(v) [m²/s²]", True),
    "leader_error": ("leader error e_f / e_s", True),
}


def _colour(name: str, index: int) -> str:
    return _COLOURS.get(name, _PALETTE[index % len(_PALETTE)])


def plot_box_sweep(
    records: Sequence[dict[str, Any]],
    controllers: Sequence[str],
    conditions: Sequence[str],
    metrics: Sequence[str],
    path: Path,
    title: str = "",
) -> None:
    """The paper's box plots: per condition, one box per controller side by side (median,
    quartiles, whiskers to min/max within 1.5 IQR, outliers as points); one panel per metric."""
    fig, axes = plt.subplots(1, len(metrics), figsize=(5.2 * len(metrics), 3.8), squeeze=False)
    width = 0.8 / max(len(controllers), 1)
    for ax, metric in zip(axes[0], metrics, strict=True):
        label, log = _LABELS.get(metric, (metric, False))
        for ci, ctrl in enumerate(controllers):
            data = [
                [r[metric] for r in records if r["controller"] == ctrl and r["condition"] == cond]
                for cond in conditions
            ]
            positions = [i + (ci - (len(controllers) - 1) / 2) * width for i in range(len(conditions))]
            colour = _colour(ctrl, ci)
            ax.boxplot(
                data,
                positions=positions,
                widths=width * 0.9,
                patch_artist=True,
                boxprops={"facecolor": colour, "alpha": 0.55, "edgecolor": colour},
                medianprops={"color": "black"},
                whiskerprops={"color": colour},
                capprops={"color": colour},
                flierprops={"marker": ".", "markeredgecolor": colour, "markersize": 4},
            )
            ax.plot([], [], color=colour, lw=6, alpha=0.55, label=ctrl)
        ax.set_xticks(range(len(conditions)))
        ax.set_xticklabels([c.replace(", ", "\n") for c in conditions], fontsize=8)
        if log:
            ax.set_yscale("log")
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].legend(fontsize=8)
    _finish(fig, path, title)


def plot_trajectories(examples: dict[str, Any], path: Path, title: str = "", index: int = 0) -> None:
    """One rollout per controller: agent paths (leader in red, target as a blue cross)."""
    names = list(examples)
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 4.2), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        states = examples[name].states
        pos = states.positions[index]  # (T+1, N, 2)
        leader = int(states.leader[index, 0]) if hasattr(states, "leader") else -1
        for agent in range(pos.shape[1]):
            is_leader = agent == leader
            ax.plot(
                pos[:, agent, 0],
                pos[:, agent, 1],
                lw=1.4 if is_leader else 0.7,
                color="#d62728" if is_leader else "#c9a227",
                alpha=0.9 if is_leader else 0.6,
            )
        ax.scatter(pos[-1, :, 0], pos[-1, :, 1], s=10, color="#c9a227", zorder=3)
        if leader >= 0:
            ax.scatter(
                pos[-1, leader, 0], pos[-1, leader, 1], s=25, color="#d62728", zorder=4, label="leader"
            )
        if hasattr(states, "target"):
            target = states.target[index, 0]
            ax.scatter([target[0]], [target[1]], marker="x", s=60, color="#1f3fbf", zorder=5, label="target")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.legend(fontsize=7, loc="best")
    _finish(fig, path, title)
