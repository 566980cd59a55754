"""Is the value function the bottleneck? (docs/results.md, 1b)

    python benchmarks/diagnostics/value_check.py frozenlake-weak 0.6 [SEEDS] [key=value ...]

For FrozenLake datasets of ``benchmarks/methods.py`` (same bench budget, same cache under
``--home``'s default /tmp/d2t2-bench), loads the IQL value stage of each seed (training it if it
is not cached) and evaluates *exactly*, on the true model, the success probability within 100
steps of argmax_a Q(s, a) and of the IQL actor, next to the optimum. Extra ``key=value`` are
pipeline overrides (e.g. ``stages.value.trainer.max_steps=10000``).
"""

import sys

from bench_setup import bench_methods, use_bench_home

use_bench_home()
methods = bench_methods()

import numpy as np  # noqa: E402
import torch  # noqa: E402

from d2t2.envs.frozenlake import (  # noqa: E402
    finite_horizon_value_iteration,
    policy_success_probability,
    resolve_desc,
    transition_model,
)
from d2t2.pipeline import run_pipeline  # noqa: E402

HORIZON = 100


def main() -> None:
    task, p = sys.argv[1], sys.argv[2]
    seeds = [int(x) for x in sys.argv[3].split(",")] if len(sys.argv) > 3 else range(5)
    user = dict(a.split("=", 1) for a in sys.argv[4:])
    desc = resolve_desc("4x4")
    trans, reward, terminal, start = transition_model(desc, float(p))
    values, _ = finite_horizon_value_iteration(trans, reward, terminal, HORIZON)
    optimum = float(start @ values[HORIZON])
    n_s, n_a = trans.shape[:2]

    def exact(actions: np.ndarray) -> float:
        stationary = np.broadcast_to(np.eye(n_a)[actions], (HORIZON, n_s, n_a))
        return policy_success_probability(stationary, desc, float(p), HORIZON)

    print(f"| seed | argmax Q | IQL actor | optimum |  ({task}, p = {p}, {user or 'bench budget'})")
    for seed in seeds:
        overrides = {
            **methods.BENCH,
            "data.recipe_params.p": p,
            **methods.TASKS[task]["extra"](p),
            "seed": seed,
            "data.seed": seed,
            **user,
        }
        result = run_pipeline(
            "frozenlake-iql", overrides, progress=False, evaluate=False, register=False
        )
        stage = result.stages["value"].module
        states = torch.eye(n_s)
        with torch.no_grad():
            q = torch.stack(
                [stage.q_value(states, torch.full((n_s,), a)) for a in range(n_a)], 1
            ).numpy()
            actor = stage.act(states).numpy().astype(int).reshape(-1)
        print(f"| {seed} | {exact(q.argmax(1)):.3f} | {exact(actor):.3f} | {optimum:.3f} |")


if __name__ == "__main__":
    main()
