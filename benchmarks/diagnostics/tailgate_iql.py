"""Is Tailgate's critic right about crashes? (docs/results.md, Tailgate; docs/methods.md)

    python benchmarks/diagnostics/tailgate_iql.py [D_MARK] [SEED] [EXPECTILES] [key=value ...]
        [--quick]

As ``benchmarks/methods.py`` trains it (cache under $D2T2_HOME, default /tmp/d2t2-bench),
trains / loads IQL for each expectile (default
0.7,0.5) and prints, on the evaluation episodes of ``methods.py``: the IQL actor's return and
crash rate; the same for the greedy policy of the learned Q over a 21-point grid of [-1, 1]
(what a critic that picked continuous actions itself would do); the median spread of Q over
that grid on the dataset's states; the correlation of the actor's actions with the data's; and
where the policy's advantage weighting (``stages.policy.params.weighting=advantage``, adv_beta 1)
would put its weight: the share of it on the steps of the data's crash episodes, against their
share of the steps.
Extra ``key=value`` are pipeline overrides (e.g. ``stages.value.trainer.max_steps=2000``).
``--quick``: ``--smoke`` budgets in a temporary folder, 2 episodes (tests/test_benchmarks.py).
"""

import sys

from bench_setup import bench_methods, quick_mode, use_bench_home

QUICK = quick_mode()
use_bench_home()
methods = bench_methods()

import numpy as np  # noqa: E402
import torch  # noqa: E402

from d2t2.data.sources import load_trajectories  # noqa: E402
from d2t2.envs.tailgate import TailgateEnv  # noqa: E402
from d2t2.pipeline import run_pipeline  # noqa: E402
from d2t2.stages.common import advantage_stats, advantage_weights  # noqa: E402

GRID = torch.linspace(-1.0, 1.0, 21)


def grid_q(stage, states: torch.Tensor, previous: torch.Tensor) -> torch.Tensor:
    """Q(s, a) (N, len(GRID)) of raw states (after the raw ``previous`` ones) over the grid."""
    with torch.no_grad():
        return torch.stack(
            [
                stage.q_value(states, torch.full((len(states), 1), float(a)), None, previous)
                for a in GRID
            ],
            1,
        )


def greedy_q_rollouts(stage, d_mark: float, seed: int, episodes: int = 100):
    """(mean return, crash rate) of argmax_a Q(s, a) over GRID, one episode at a time."""
    returns, crashes = [], 0
    env = TailgateEnv(d_mark=d_mark)
    for episode in range(episodes):
        obs, _ = env.reset(seed=10_000 + 1000 * seed + episode)
        previous, total, done = obs, 0.0, False
        while not done:
            state = torch.as_tensor(np.stack([obs, previous]), dtype=torch.float32)
            q = grid_q(stage, state[:1], state[1:])[0]
            previous = obs
            obs, reward, terminated, truncated, info = env.step(np.array([GRID[q.argmax()]]))
            total, done = total + reward, terminated or truncated
        crashes += info.get("outcome") == "crash"
        returns.append(total)
    return float(np.mean(returns)), crashes / episodes


def main() -> None:
    args = [a for a in sys.argv[1:] if "=" not in a]
    user = dict(a.split("=", 1) for a in sys.argv[1:] if "=" in a)
    d_mark = args[0] if args else "30"
    seed = int(args[1]) if len(args) > 1 else 0
    expectiles = (args[2] if len(args) > 2 else "0.7,0.5").split(",")
    for expectile in expectiles:
        overrides = methods.combo_overrides(
            "tailgate", d_mark, seed, {"stages.value.params.expectile": float(expectile), **user}
        )
        result = run_pipeline(
            "tailgate-iql", overrides, smoke=QUICK, progress=False, evaluate=False, register=False
        )
        evaluation = methods.evaluate_combo(result.bundle_path, "tailgate", seed, QUICK)
        stage = result.stages["value"].module
        store = load_trajectories(result.dataset_id)
        states = torch.as_tensor(store.observations, dtype=torch.float32)
        previous = torch.as_tensor(store.previous_observations, dtype=torch.float32)
        with torch.no_grad():
            acted = stage.act(states, previous).numpy().reshape(-1)
        corr = np.corrcoef(acted, store.actions.reshape(-1))[0, 1]
        rows = torch.randperm(len(states), generator=torch.Generator().manual_seed(0))[:2000]
        q = grid_q(stage, states[rows], previous[rows])
        spread = float((q.max(1).values - q.min(1).values).median())
        greedy_return, greedy_crash = greedy_q_rollouts(
            stage, float(d_mark), seed, 2 if QUICK else 100
        )
        labels = stage.compute_labels(store)
        stats = advantage_stats(labels, np.arange(store.num_steps))
        weights = advantage_weights(
            {k: torch.from_numpy(labels[k]) for k in ("q_value", "value")}, stats, 1.0, 100.0
        ).numpy()
        crashed = store.terminations[store.episode_ends][store.episode_index]
        crash_weight = float(weights[crashed].sum() / weights.sum())
        m = evaluation.metrics
        print(
            f"d_mark {d_mark} seed {seed} expectile {expectile} {user or ''}: IQL actor return "
            f"{m['return_mean']:.3f} crash {m['crash_rate']:.2f}; argmax-Q over the grid return "
            f"{greedy_return:.3f} crash {greedy_crash:.2f}; Q spread over a (median) {spread:.3f}; "
            f"actor-vs-data action correlation {corr:.3f}; advantage weight on crash episodes "
            f"{crash_weight:.3f} of the total for {crashed.mean():.3f} of the steps",
            flush=True,
        )


if __name__ == "__main__":
    main()
