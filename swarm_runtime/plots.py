"""Figures: training curves, the paper's box plots, trajectory pictures (matplotlib, Agg)."""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from swarm_runtime.outputs.run_stats import ProbeSummary
from swarm_runtime.tasks.base import Scene


def _finish(fig: Any, path: Path, title: str) -> None:
    """Title, layout, save to ``path`` (folders created) and free the figure."""
    if title:
        import textwrap

        width = max(30, int(fig.get_figwidth() * 11))  # characters that fit the figure at the title size
        fig.suptitle("\n".join(textwrap.fill(line, width) for line in title.split("\n")))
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


def plot_probe(gaps: np.ndarray, summary: ProbeSummary, path: Path, time_step: float) -> None:
    """A probed run: ‖x − x′‖∞ per step (median and range over agents, log) beside the decay
    𝒜_δ^t that the certificate allows from the first step's gap (largest 𝒜_δ over layers)."""
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    steps = np.arange(gaps.shape[0])
    # A step where every agent's gap is 0 (or none was measured) is a column of NaN here: numpy
    # warns "All-NaN slice" for it, and NaN is the value wanted (matplotlib leaves a gap).
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        positive = np.where(gaps > 0, gaps, np.nan)
        median = np.nanmedian(positive, axis=1)
        low, high = np.nanmin(positive, axis=1), np.nanmax(positive, axis=1)
        lowest, highest = (float(np.nanmin(v)) if np.isfinite(v).any() else np.nan for v in (low, high))
    ax.fill_between(steps, low, high, color="#1f77b4", alpha=0.2, label="range over agents")
    ax.plot(steps, median, color="#1f77b4", label=f"median (rate {summary.rate_per_step or 0:.3g}/step)")
    diss = summary.diss or []
    if diss and np.isfinite(median[0]):
        bound = max(diss)
        with np.errstate(over="ignore"):
            allowed = median[0] * bound ** steps.astype(float)
        ax.plot(
            steps,
            allowed,
            "k--",
            lw=1,
            label=rf"$\mathcal{{A}}_\delta^t$ from step 0 ($\mathcal{{A}}_\delta$ = {bound:.3g})",
        )
        # the allowed decay would otherwise squash the measured curve at the bottom of the axis
        if np.isfinite(lowest) and np.isfinite(highest):
            ax.set_ylim(bottom=max(lowest / 10, 1e-300), top=10 * highest)
    if np.isfinite(highest):
        ax.set_yscale("log")
    ax.set_xlabel(f"step (T = {time_step:g} s)")
    ax.set_ylabel(r"$\|x - x'\|_\infty$")
    ax.set_title("live δISS probe: GGNN state vs a shadow started elsewhere")
    ax.legend(fontsize=8)
    _finish(fig, path, "")


_COLOURS = {"expert": "#4d4d4d"}
_PALETTE = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b"]


def _colour(name: str, index: int) -> str:
    return _COLOURS.get(name, _PALETTE[index % len(_PALETTE)])


def plot_box_sweep(
    records: Sequence[dict[str, Any]],
    controllers: Sequence[str],
    conditions: Sequence[tuple[str, str]],
    metrics: Sequence[str],
    path: Path,
    title: str = "",
    labels: dict[str, str] | None = None,
) -> None:
    """The paper's box plots: per condition (key, label), one box per controller side by side
    (median, quartiles, whiskers to min/max within 1.5 IQR, outliers as points; every seed of a
    controller pooled); one panel per metric, on a log axis."""
    fig, axes = plt.subplots(1, len(metrics), figsize=(5.2 * len(metrics), 3.8), squeeze=False)
    width = 0.8 / max(len(controllers), 1)
    for ax, metric in zip(axes[0], metrics, strict=True):
        label = (labels or {}).get(metric, metric)
        positive, drawn = True, False
        for ci, ctrl in enumerate(controllers):
            # Runs where the metric does not apply (NaN: a travel time of a failed run) are not drawn.
            data = [
                [
                    float(r[metric])
                    for r in records
                    if r["controller"] == ctrl and r["condition_key"] == key and np.isfinite(float(r[metric]))
                ]
                for key, _ in conditions
            ]
            positive = positive and all(v > 0 for values in data for v in values)
            drawn = any(values for values in data) or drawn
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
        ax.set_xticklabels([text.replace(", ", "\n") for _, text in conditions], fontsize=8)
        ax.set_yscale("log" if positive and drawn else "linear")
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].legend(fontsize=8)
    _finish(fig, path, title)


def plot_trajectories(
    examples: dict[str, Any],
    path: Path,
    title: str = "",
    index: int = 0,
    scene: Callable[[Any, int], Scene] | None = None,
) -> None:
    """One rollout per controller: agent paths from start (hollow circles) to end (dots), grey marks at
    a quarter, half and three quarters of the run (time), and what the task's ``scene`` adds (an
    agent drawn apart in red, markers, filled obstacles)."""
    names = list(examples)
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 4.2), squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        states = examples[name].states
        pos = states.positions[index]  # (T+1, N, 2)
        shown = scene(states, index) if scene is not None else Scene()
        for polygon in shown.polygons:
            ax.fill(polygon[:, 0], polygon[:, 1], color="#9e9e9e", alpha=0.6, lw=0, zorder=1)
        marked = -1 if shown.highlight is None else shown.highlight
        for agent in range(pos.shape[1]):
            is_marked = agent == marked
            ax.plot(
                pos[:, agent, 0],
                pos[:, agent, 1],
                lw=1.4 if is_marked else 0.7,
                color="#d62728" if is_marked else "#c9a227",
                alpha=0.9 if is_marked else 0.6,
            )
        # start: hollow circles; every 0.5 of the horizon a small tick shows where time went
        ax.scatter(
            pos[0, :, 0],
            pos[0, :, 1],
            s=18,
            facecolors="none",
            edgecolors="#555555",
            lw=0.7,
            zorder=3,
            label="start",
        )
        for frac, alpha in ((0.25, 0.35), (0.5, 0.55), (0.75, 0.75)):
            t = int(frac * (pos.shape[0] - 1))
            ax.scatter(pos[t, :, 0], pos[t, :, 1], s=4, color="#7f7f7f", alpha=alpha, zorder=3)
        ax.scatter(pos[-1, :, 0], pos[-1, :, 1], s=10, color="#c9a227", zorder=3, label="end")
        if marked >= 0:
            ax.scatter(
                pos[-1, marked, 0],
                pos[-1, marked, 1],
                s=25,
                color="#d62728",
                zorder=4,
                label=shown.highlight_label or None,
            )
        for point in shown.points:
            x, y = point.xy
            ax.scatter([x], [y], marker=point.marker, s=60, color=point.colour, zorder=5, label=point.label)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.legend(fontsize=7, loc="best")
    _finish(fig, path, title)


def plot_sweep_heatmaps(
    cells: Sequence[dict[str, Any]],
    comparisons: Sequence[dict[str, Any]],
    controllers: Sequence[str],
    agents: Sequence[int],
    latencies: Sequence[float],
    drops: Sequence[float],
    metric: str,
    label: str,
    difference: dict[str, str] | None,
    path: Path,
    title: str = "",
) -> None:
    """One heatmap per team size (rows) and controller (columns) over latency × drop, one colour
    scale for all of them; a last column with the paired difference B − A (diverging scale,
    * where the paired test gives p < 0.05). ``metric`` is "failure" or a headline metric."""
    import numpy as np
    from matplotlib.colors import LogNorm, Normalize, TwoSlopeNorm

    def value(cell: dict[str, Any]) -> float:
        return float(cell["failure"]["rate"] if metric == "failure" else cell[metric]["median"])

    grids: dict[tuple[int, str], Any] = {}
    for n in agents:
        for name in controllers:
            grid = np.full((len(drops), len(latencies)), np.nan)
            for c in cells:
                if c["agents"] == n and c["controller"] == name:
                    grid[drops.index(c["drop"]), latencies.index(c["latency_ms"])] = value(c)
            grids[(n, name)] = grid
    values = np.concatenate([g[np.isfinite(g)] for g in grids.values()]) if grids else np.zeros(0)
    if metric == "failure":
        norm: Any = Normalize(0.0, 1.0)
    elif values.size and values.min() > 0 and values.max() / values.min() > 20:
        norm = LogNorm(values.min(), values.max())
    else:
        norm = Normalize(values.min() if values.size else 0.0, values.max() if values.size else 1.0)
    columns = len(controllers) + (difference is not None)
    fig, axes = plt.subplots(
        len(agents),
        columns,
        figsize=(3.4 * columns + 1.2, 2.9 * len(agents) + 0.6),
        squeeze=False,
        layout="constrained",
    )
    key = "failure" if metric == "failure" else metric
    last_image = None
    for row, n in enumerate(agents):
        for col, name in enumerate(controllers):
            ax = axes[row][col]
            grid = grids[(n, name)]
            last_image = ax.imshow(grid, origin="lower", cmap="viridis", norm=norm, aspect="auto")
            _annotate(ax, grid, "{:.0%}" if metric == "failure" else "{:.3g}")
            _heatmap_axes(ax, latencies, drops, f"{name}, N = {n}")
        if difference is not None:
            ax = axes[row][-1]
            diff = np.full((len(drops), len(latencies)), np.nan)
            marks = np.zeros_like(diff, dtype=bool)
            rates = {
                (c["controller"], c["drop"], c["latency_ms"]): value(c) for c in cells if c["agents"] == n
            }
            for comp in comparisons:
                if comp["agents"] != n:
                    continue
                i, j = drops.index(comp["drop"]), latencies.index(comp["latency_ms"])
                if metric == "failure":
                    diff[i, j] = (
                        rates[(comp["b"], comp["drop"], comp["latency_ms"])]
                        - rates[(comp["a"], comp["drop"], comp["latency_ms"])]
                    )
                else:
                    diff[i, j] = comp[key]["median_difference"]
                test = comp[key].get("mcnemar") or comp[key]  # exact where each side has one seed
                p = test["p"]
                marks[i, j] = p is not None and p < 0.05
            limit = float(np.nanmax(np.abs(diff))) if np.isfinite(diff).any() else 1.0
            limit = limit or 1.0
            image = ax.imshow(
                diff, origin="lower", cmap="RdBu_r", norm=TwoSlopeNorm(0.0, -limit, limit), aspect="auto"
            )
            _annotate(ax, diff, "{:+.0%}" if metric == "failure" else "{:+.2g}", marks)
            _heatmap_axes(ax, latencies, drops, f"{difference['b']} − {difference['a']}, N = {n}")
            fig.colorbar(image, ax=ax, label="difference")
    if last_image is not None:
        fig.colorbar(last_image, ax=axes[:, len(controllers) - 1].tolist(), label=label)
    if title:
        fig.suptitle(title + ("\n(difference: * paired test p < 0.05)" if difference is not None else ""))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _annotate(ax: Any, grid: Any, fmt: str, marks: Any = None) -> None:
    import numpy as np

    for (i, j), v in np.ndenumerate(grid):
        if np.isfinite(v):
            star = "*" if marks is not None and marks[i, j] else ""
            ax.text(
                j,
                i,
                fmt.format(v) + star,
                ha="center",
                va="center",
                fontsize=7,
                color="white",
                path_effects=None,
                bbox={"facecolor": "black", "alpha": 0.25, "pad": 1, "lw": 0},
            )


def _heatmap_axes(ax: Any, latencies: Sequence[float], drops: Sequence[float], title: str) -> None:
    ax.set_xticks(range(len(latencies)))
    ax.set_xticklabels([f"{v:g}" for v in latencies])
    ax.set_yticks(range(len(drops)))
    ax.set_yticklabels([f"{v:g}" for v in drops])
    ax.set_xlabel("latency [ms]")
    ax.set_ylabel("drop probability")
    ax.set_title(title, fontsize=9)


def animate_trajectories(
    examples: dict[str, Any],
    path: Path,
    title: str = "",
    index: int = 0,
    scene: Callable[[Any, int], Scene] | None = None,
    frames: int = 40,
    fps: int = 8,
    dpi: int = 60,
) -> None:
    """A GIF of one rollout per controller side by side (every agent's trail, the task's ``scene``
    drawn as in :func:`plot_trajectories`), ``frames`` frames spread over the run."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    names = list(examples)
    fig, axes = plt.subplots(1, len(names), figsize=(3.6 * len(names), 3.8), squeeze=False)
    steps = examples[names[0]].states.positions.shape[1]
    shown_steps = np.unique(np.linspace(0, steps - 1, min(frames, steps)).astype(int))
    trails, heads = [], []
    for ax, name in zip(axes[0], names, strict=True):
        states = examples[name].states
        pos = states.positions[index]
        shown = scene(states, index) if scene is not None else Scene()
        for polygon in shown.polygons:
            ax.fill(polygon[:, 0], polygon[:, 1], color="#9e9e9e", alpha=0.6, lw=0, zorder=1)
        for point in shown.points:
            ax.scatter([point.xy[0]], [point.xy[1]], marker=point.marker, s=30, color=point.colour, zorder=5)
        lo, hi = pos.reshape(-1, 2).min(axis=0) - 0.5, pos.reshape(-1, 2).max(axis=0) + 0.5
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal", adjustable="box")
        ax.set_title(f"{name} ({hi[0] - lo[0]:.0f} m wide)", fontsize=9)
        # No tick labels: laying out their text again for every frame is most of a frame's cost.
        ax.set_xticks([])
        ax.set_yticks([])
        trails.append([ax.plot([], [], lw=0.7, color="#c9a227", alpha=0.6)[0] for _ in range(pos.shape[1])])
        heads.append(ax.scatter(pos[0, :, 0], pos[0, :, 1], s=12, color="#c9a227", zorder=4))
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()

    def draw(frame: int) -> list[Any]:
        t = int(shown_steps[frame])
        artists: list[Any] = []
        for name, lines, head in zip(names, trails, heads, strict=True):
            pos = examples[name].states.positions[index]
            t_here = min(t, pos.shape[0] - 1)
            for agent, line in enumerate(lines):
                line.set_data(pos[: t_here + 1, agent, 0], pos[: t_here + 1, agent, 1])
            head.set_offsets(pos[t_here])
            artists += [*lines, head]
        return artists

    animation = FuncAnimation(fig, draw, frames=len(shown_steps), blit=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    animation.save(path, writer=PillowWriter(fps=fps), dpi=dpi)
    plt.close(fig)
