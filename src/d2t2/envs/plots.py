"""The tasks' own evaluation plots, and the matplotlib helpers every PNG plot shares.

matplotlib's Agg canvas is used directly (headless, no pyplot state) and imported inside the
functions, so importing this module stays cheap. A plot takes the evaluation result (its
``metrics``, ``traces`` and ``task`` facts, see :class:`d2t2.evaluation.EvaluationResult`) and
the path to write; :data:`d2t2.envs.tasks.TASKS` says which task draws which plot:

* ``tailgate_traces.png`` - Tailgate: gap to the lead car and ego speed over time, one line per
  episode (crashes in red, the 5 m crash gap dotted);
* ``frozenlake_visits.png`` - FrozenLake: how often each cell was visited;
* ``frozenlake_guidance.png`` - FrozenLake with a D2T2 method: how often each cell is the
  argmax of the predicted guidance G_t, and an arrow from every visited cell to the cell its
  guidance most often points at.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from d2t2.envs.tailgate import CRASH_GAP, DT, HORIZON
from d2t2.home import atomic_path

MAX_TRACES = 50


def figure(width: float = 6.4, height: float = 4.8):
    """A matplotlib Figure on an Agg canvas (no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def save(fig, path: Path) -> Path:
    """Lay ``fig`` out and write it to ``path`` as a PNG, atomically."""
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


# --- Tailgate ----------------------------------------------------------------------------------


def plot_tailgate(result, path: Path) -> Path:
    fig = figure(7.0, 5.6)
    ax_gap, ax_speed = fig.subplots(2, 1, sharex=True)
    for trace in result.traces[:MAX_TRACES]:
        obs = np.asarray(trace["observations"])  # [ego_x, ego_v, lead_x, lead_v]
        times = np.arange(len(obs)) * DT
        color = "tab:red" if trace["outcome"] == "crash" else "tab:blue"
        ax_gap.plot(times, obs[:, 2] - obs[:, 0], color=color, alpha=0.4, linewidth=1)
        ax_speed.plot(times, obs[:, 1], color=color, alpha=0.4, linewidth=1)
    ax_gap.axhline(CRASH_GAP, color="red", linestyle=":", linewidth=1)
    ax_gap.set_ylabel("gap to lead (m)")
    rate = result.metrics.get("crash_rate", float("nan"))
    ax_gap.set_title(f"Tailgate: crash rate {rate:.1%} (crashes in red)")
    ax_speed.set_ylabel("ego speed (m/s)")
    ax_speed.set_xlabel("time (s)")
    ax_speed.set_xlim(0.0, HORIZON * DT)
    return save(fig, path)


# --- FrozenLake --------------------------------------------------------------------------------


def _cells(trace_rows) -> np.ndarray:
    """One-hot FrozenLake observations (or guidance vectors) -> cell indices (argmax)."""
    rows = np.asarray(trace_rows)
    return rows.argmax(axis=1) if rows.size else np.zeros(0, dtype=np.int64)


def _grid(ax, counts: np.ndarray, desc: list[str], title: str) -> None:
    nrow, ncol = len(desc), len(desc[0])
    image = ax.imshow(counts.reshape(nrow, ncol), cmap="viridis")
    for r in range(nrow):
        for c in range(ncol):
            ax.text(c, r, desc[r][c], ha="center", va="center", color="white", fontsize=12)
    ax.set_xticks(range(ncol))
    ax.set_yticks(range(nrow))
    ax.set_title(title)
    ax.figure.colorbar(image, ax=ax, fraction=0.046, pad=0.04)


def plot_frozenlake_visits(result, path: Path) -> Path:
    desc = result.task["frozenlake_map"]
    n = len(desc) * len(desc[0])
    counts = np.zeros(n)
    for trace in result.traces:
        np.add.at(counts, _cells(trace["observations"]), 1)
    fig = figure(5.6, 4.8)
    _grid(fig.add_subplot(), counts, desc, "state visitation (steps)")
    return save(fig, path)


def plot_frozenlake_guidance(result, path: Path) -> Path:
    desc = result.task["frozenlake_map"]
    ncol, n = len(desc[0]), len(desc) * len(desc[0])
    counts = np.zeros(n)
    pointed: dict[int, Counter] = {}
    for trace in result.traces:
        states = _cells(trace["observations"][: len(trace["guidance"])])
        targets = _cells(trace["guidance"])
        np.add.at(counts, targets, 1)
        for s, g in zip(states, targets, strict=True):
            pointed.setdefault(int(s), Counter())[int(g)] += 1
    fig = figure(5.6, 4.8)
    ax = fig.add_subplot()
    _grid(ax, counts, desc, "argmax of the guidance G_t (arrows: visited -> most common)")
    for s, counter in pointed.items():
        g = counter.most_common(1)[0][0]
        if g != s:
            ax.annotate(
                "",
                xy=(g % ncol, g // ncol),
                xytext=(s % ncol, s // ncol),
                arrowprops={"arrowstyle": "->", "color": "orange", "alpha": 0.8},
            )
    return save(fig, path)


__all__ = [
    "MAX_TRACES",
    "figure",
    "plot_frozenlake_guidance",
    "plot_frozenlake_visits",
    "plot_tailgate",
    "save",
]
