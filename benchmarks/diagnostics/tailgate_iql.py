"""Why IQL crashes on Tailgate (docs/results.md, 2): its expectile, or its Markov actor?

    python benchmarks/diagnostics/tailgate_iql.py [D_MARK] [SEED] [EXPECTILES]

With the bench budget of ``benchmarks/methods.py`` (cache under $D2T2_HOME, default
/tmp/d2t2-bench), trains / loads IQL for each expectile (default 0.7,0.5), prints its return and
crash rate on the evaluation episodes of ``methods.py``, and the correlation of its actor's
actions with the dataset's on the dataset's states.
"""

import sys

from bench_setup import bench_methods, use_bench_home

use_bench_home()
methods = bench_methods()

import numpy as np  # noqa: E402
import torch  # noqa: E402

from d2t2.data.sources import load_trajectories  # noqa: E402
from d2t2.evaluation import evaluate_bundle  # noqa: E402
from d2t2.pipeline import run_pipeline  # noqa: E402


def main() -> None:
    d_mark = sys.argv[1] if len(sys.argv) > 1 else "30"
    seed = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    expectiles = (sys.argv[3] if len(sys.argv) > 3 else "0.7,0.5").split(",")
    for expectile in expectiles:
        overrides = {
            **methods.BENCH,
            "data.recipe_params.d_mark": d_mark,
            "seed": seed,
            "data.seed": seed,
            "stages.value.params.expectile": float(expectile),
        }
        result = run_pipeline(
            "tailgate-iql", overrides, progress=False, evaluate=False, register=False
        )
        evaluation = evaluate_bundle(
            result.bundle_path, episodes=100, num_envs=10, seed=10_000 + 1000 * seed, progress=False
        )
        store = load_trajectories(result.dataset_id)
        states = torch.as_tensor(store.observations, dtype=torch.float32)
        with torch.no_grad():
            acted = result.stages["value"].module.act(states).numpy().reshape(-1)
        corr = np.corrcoef(acted, store.actions.reshape(-1))[0, 1]
        m = evaluation.metrics
        print(
            f"d_mark {d_mark} seed {seed} expectile {expectile}: return {m['return_mean']:.3f} "
            f"crash {m['crash_rate']:.2f}, actor-vs-data action correlation {corr:.3f}"
        )


if __name__ == "__main__":
    main()
