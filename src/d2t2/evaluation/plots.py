"""PNG plots of an evaluation (matplotlib's Agg canvas directly: headless, no pyplot state).

* ``returns.png`` - every task: the distribution of episode returns, mean marked;
* the task's own plots, as its record lists them (:data:`d2t2.envs.tasks.TASKS`, drawn by
  :mod:`d2t2.envs.plots`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from d2t2.envs.plots import figure, save
from d2t2.envs.tasks import task_of


def plot_returns(result, path: Path) -> Path:
    returns = np.array([e["return"] for e in result.episodes], dtype=np.float64)
    fig = figure()
    ax = fig.add_subplot()
    bins = min(30, max(5, len(np.unique(returns))))
    ax.hist(returns, bins=bins, color="tab:blue", alpha=0.8)
    mean, se = result.metrics["return_mean"], result.metrics["return_se"]
    ax.axvline(mean, color="black", linestyle="--", label=f"mean {mean:.3g} ± {se:.2g} (se)")
    ax.set_xlabel("episode return")
    ax.set_ylabel("episodes")
    ax.set_title(f"{result.config['env_id']}: {len(returns)} episodes")
    ax.legend(loc="best", fontsize="small")
    return save(fig, path)


def write_plots(result, out: Path) -> dict[str, Path]:
    """Every plot that applies to the result's task; returns name -> path."""
    written = {"plot_returns": plot_returns(result, out / "returns.png")}
    task = task_of(result.config["env_id"])
    for plot in task.plots if task is not None else ():
        if plot.applies(result):
            written[plot.key] = plot.draw(result, out / plot.filename)
    return written


__all__ = ["write_plots"]
