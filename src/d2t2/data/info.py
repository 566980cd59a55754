"""``d2t2 data info``: a dataset described in numbers a user checks before training."""

from __future__ import annotations

import numpy as np

from d2t2.data.sources import load_trajectories
from d2t2.data.trajectories import Trajectories
from d2t2.envs.outcomes import outcome_rates


def describe(source: str) -> dict:
    """Episodes, steps, returns, episode lengths, spaces and task rates of a dataset."""
    return summarize(load_trajectories(source))


def summarize(trajectories: Trajectories) -> dict:
    returns = trajectories.episode_returns()
    lengths = trajectories.episode_lengths
    episode_rewards = np.split(trajectories.rewards, trajectories.episode_starts[1:-1])
    terminated = trajectories.terminations[trajectories.episode_ends]
    summary = {
        "source": trajectories.source,
        "env_id": trajectories.env_id,
        "env_kwargs": trajectories.env_kwargs,
        "episodes": trajectories.num_episodes,
        "steps": trajectories.num_steps,
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "return_min": float(returns.min()),
        "return_max": float(returns.max()),
        "length_mean": float(lengths.mean()),
        "length_min": int(lengths.min()),
        "length_max": int(lengths.max()),
        "terminated_fraction": float(terminated.mean()),
        "observation_space": str(trajectories.observation_space),
        "action_space": str(trajectories.action_space),
        "obs_dim": trajectories.obs_dim,
        "obs_layout": {k: list(v) for k, v in trajectories.obs_layout.items()},
        "discrete_actions": trajectories.discrete_actions,
        "ref_min_score": trajectories.ref_min_score,
        "ref_max_score": trajectories.ref_max_score,
    }
    summary.update(outcome_rates(trajectories.env_id, episode_rewards, terminated))
    return summary


def render_summary(summary: dict) -> None:
    """Print the summary as a table for people."""
    # rich only when printing: --json and describe() do without it.
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"dataset {summary['source']}", show_header=False)
    table.add_column("field", style="bold")
    table.add_column("value")

    def row(name: str, value: object) -> None:
        table.add_row(name, str(value))

    row("environment", summary["env_id"] or "(none recorded)")
    if summary["env_kwargs"]:
        row("env kwargs", summary["env_kwargs"])
    row("episodes", f"{summary['episodes']:,}")
    row("steps", f"{summary['steps']:,}")
    row(
        "return mean ± std",
        f"{summary['return_mean']:.4g} ± {summary['return_std']:.3g}",
    )
    row("return min / max", f"{summary['return_min']:.4g} / {summary['return_max']:.4g}")
    row(
        "episode length mean (min-max)",
        f"{summary['length_mean']:.1f} ({summary['length_min']}-{summary['length_max']})",
    )
    row("episodes ending in termination", f"{summary['terminated_fraction']:.1%}")
    for rate in ("success_rate", "crash_rate"):
        if rate in summary:
            row(rate.replace("_", " "), f"{summary[rate]:.1%}")
    if summary["ref_min_score"] is not None:
        row(
            "reference scores (min / max)",
            f"{summary['ref_min_score']} / {summary['ref_max_score']}",
        )
    row("observation space", summary["observation_space"])
    if len(summary["obs_layout"]) > 1:
        row("observation layout", summary["obs_layout"])
    row("action space", summary["action_space"])
    Console().print(table)
