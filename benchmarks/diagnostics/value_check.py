"""Is the value function good enough to steer by? (docs/results.md, 1b; issue 16 item 3)

    python benchmarks/diagnostics/value_check.py TASK P [SEEDS] [key=value ...] [--quick]

TASK is a FrozenLake task of ``benchmarks/methods.py`` (``frozenlake``, ``frozenlake-weak``,
``frozenlake-mixture``, ``frozenlake-stationary``), P the intended-move probability. For each
seed it loads the IQL value stage of that seed's dataset as ``benchmarks/methods.py`` trains it (training it if it is not
cached under ``$D2T2_HOME``, default /tmp/d2t2-bench) and evaluates *exactly*, on the true
model, the success probability within 100 steps of

* ``argmax Q``: the greedy policy of the learned Q (time-dependent, argmax_a Q(s, a, t), when
  the critic is time-aware),
* the IQL actor (greedy),
* the data's greedy behaviour (the recipe's metadata: what a perfect behaviour cloner gets),
* the greedy policy of IQL's *fixed point* on the data: the MDP the dataset's transitions
  estimate (counts), solved exactly with V the stage's expectile of Q over the data's action
  frequencies - what the learner converges to with unlimited updates and an exact critic,
* the optimum of that data MDP (V the max over the actions the data has in each cell): the best
  any learner that trusts only the data can do,

and counts the visited cells where the IQL actor's action differs from the data's most
frequent action there (0 = the actor is behaviour cloning). ``V(start)`` compares the learned V
at the start with 100 steps left to the fixed point's and the true optimum's: a learned V near
the fixed point's and below the optimum is the expectile's in-sample underestimate (the data
rarely takes the best action), not the learner's error. Extra ``key=value`` are pipeline
overrides (e.g. ``stages.value.trainer.max_steps=10000``).

The check (exit status 1 when it fails): at p = 0.6, argmax Q reaches ``MIN_GREEDY_Q[TASK]``
on every seed (0.65 on the epsilon-greedy data, 0.55 on the weak set; the best *stationary*
policy reaches ~0.733, the gamma = 0.99 discounted-optimal one 0.7245, the time-dependent
optimum 0.822), and the IQL actor differs from behaviour cloning on at least one cell.
``--quick``: ``--smoke`` budgets in a temporary folder, no check (tests/test_benchmarks.py).
"""

import sys

from bench_setup import bench_methods, quick_mode, use_bench_home

QUICK = quick_mode()
use_bench_home()
methods = bench_methods()

import numpy as np  # noqa: E402
import torch  # noqa: E402

from d2t2.data.sources import load_trajectories  # noqa: E402
from d2t2.envs.frozenlake import (  # noqa: E402
    empirical_model,
    finite_horizon_value_iteration,
    policy_success_probability,
    resolve_desc,
    transition_model,
)
from d2t2.pipeline import run_pipeline  # noqa: E402

HORIZON = 100
#: argmax Q must reach this on every seed at p = 0.6 (issue 16)
MIN_GREEDY_Q = {"frozenlake": 0.65, "frozenlake-weak": 0.55}


def greedy_q_policy(stage, n_s: int, n_a: int) -> np.ndarray:
    """(HORIZON, S) actions of argmax_a Q(s, a[, t]) on the one-hot states."""
    states = torch.eye(n_s)
    times = range(HORIZON) if stage.time_aware else [0]
    rows = []
    with torch.no_grad():
        for t in times:
            steps = torch.full((n_s,), t)
            q = torch.stack(
                [stage.q_value(states, torch.full((n_s,), a), steps) for a in range(n_a)], 1
            )
            rows.append(q.argmax(1).numpy())
    return np.broadcast_to(np.stack(rows), (HORIZON, n_s)) if len(rows) == 1 else np.stack(rows)


def data_model(dataset_id: str, n_s: int, n_a: int):
    """:func:`empirical_model` of the dataset's transitions."""
    store = load_trajectories(dataset_id)
    return empirical_model(
        store.observations.argmax(1),
        store.actions.astype(int),
        store.next_observations.argmax(1),
        store.rewards.astype(np.float64),
        n_s,
        n_a,
    )


def main() -> int:
    task, p = sys.argv[1], sys.argv[2]
    seeds = [int(x) for x in sys.argv[3].split(",")] if len(sys.argv) > 3 else range(5)
    user = dict(a.split("=", 1) for a in sys.argv[4:])
    desc = resolve_desc("4x4")
    trans, reward, terminal, start = transition_model(desc, float(p))
    values, _ = finite_horizon_value_iteration(trans, reward, terminal, HORIZON)
    optimum = float(start @ values[HORIZON])
    n_s, n_a = trans.shape[:2]

    def exact(actions: np.ndarray) -> float:
        actions = np.broadcast_to(actions, (HORIZON, n_s))
        return policy_success_probability(np.eye(n_a)[actions], desc, float(p), HORIZON)

    threshold = MIN_GREEDY_Q.get(task) if float(p) == 0.6 and not QUICK else None
    print(
        f"| seed | argmax Q | IQL actor | greedy behaviour | actor != data's mode (cells) "
        f"| IQL's fixed point on the data | the data MDP's optimum | optimum "
        f"| V(start): learned / fixed point / optimum |  ({task}, p = {p}, "
        f"{user or 'experiment defaults'})"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    failed = []
    for seed in seeds:
        overrides = methods.combo_overrides(task, p, seed, user)
        result = run_pipeline(
            "frozenlake-iql", overrides, smoke=QUICK, progress=False, evaluate=False, register=False
        )
        stage = result.stages["value"].module
        with torch.no_grad():
            actor = stage.act(torch.eye(n_s)).numpy().astype(int).reshape(-1)
        greedy_q = exact(greedy_q_policy(stage, n_s, n_a))
        model, mean_reward, seen, frequencies = data_model(result.dataset_id, n_s, n_a)
        mode = frequencies.argmax(1)
        live = seen.any(1) & ~terminal
        differs = int((actor != mode)[live].sum())
        fixed_values, fixed_policy = finite_horizon_value_iteration(
            model,
            mean_reward,
            terminal,
            HORIZON,
            available=seen,
            action_weights=frequencies,
            expectile=float(stage.hparams.expectile),
        )
        _, data_policy = finite_horizon_value_iteration(
            model, mean_reward, terminal, HORIZON, available=seen
        )
        start_cell = int(np.argmax(start))
        steps = torch.zeros(1, dtype=torch.long) if stage.time_aware else None
        with torch.no_grad():
            learned_v = float(stage.value(torch.eye(n_s)[[start_cell]], steps)[0])
        facts = methods.recipe_facts(result.dataset_id).get("greedy_success")
        behaviour = "-" if facts is None else f"{facts:.3f}"
        print(
            f"| {seed} | {greedy_q:.3f} | {exact(actor):.3f} | {behaviour} | {differs} of "
            f"{int(live.sum())} | {exact(fixed_policy):.3f} | {exact(data_policy):.3f} "
            f"| {optimum:.3f} | {learned_v:.3f} / {fixed_values[HORIZON, start_cell]:.3f} / "
            f"{values[HORIZON, start_cell]:.3f} |",
            flush=True,
        )
        if threshold is not None and (greedy_q < threshold or differs == 0):
            failed.append(seed)
    if threshold is not None:
        verdict = "FAILED on seeds " + ", ".join(map(str, failed)) if failed else "passed"
        print(f"check (argmax Q >= {threshold} and the actor is not BC, every seed): {verdict}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
