"""Are the bench's 100 evaluation episodes enough to rank two methods? (docs/results.md, weak)

    python benchmarks/diagnostics/more_episodes.py TASK CONDITION METHODS [EPISODES] [SEED]

    e.g. ... frozenlake-weak 0.6 IQL,D2T2-steer-n 1000 50000

Loads, for seeds 0-4, the bundles ``benchmarks/methods.py`` trained for TASK / CONDITION and
each of METHODS (comma-separated, as the bench names them) from the stage cache under
``$D2T2_HOME`` (default /tmp/d2t2-bench; it refuses to train: run the bench first), evaluates
each on EPISODES (default 1000) fresh episodes (evaluation seeds from SEED + EPISODES x the
run's seed; default SEED 50000, away from the bench's 10000-14099), and prints the success rate
per seed, mean +- standard error per method and, for two methods, the paired differences
(second minus first). DT(t) (a grid of targets) is not supported.
"""

import sys

from bench_setup import bench_methods, use_bench_home

use_bench_home()
methods = bench_methods()

import numpy as np  # noqa: E402

from d2t2.evaluation import evaluate_bundle  # noqa: E402
from d2t2.pipeline import run_pipeline  # noqa: E402

SEEDS = range(5)


def mean_se(values) -> str:
    v = np.asarray(values)
    return f"{v.mean():.3f} ± {v.std(ddof=1) / len(v) ** 0.5:.3f}"


def main() -> None:
    if len(sys.argv) < 4:
        sys.exit(__doc__.split("\n\n")[1])
    task, condition, names = sys.argv[1], sys.argv[2], sys.argv[3].split(",")
    episodes = int(sys.argv[4]) if len(sys.argv) > 4 else 1000
    seed = int(sys.argv[5]) if len(sys.argv) > 5 else 50_000
    spec = methods.TASKS[task]
    scores = {}
    for name in names:
        method, evaluation = methods.METHODS[name]
        if evaluation != "plain":
            sys.exit(f"{name}: evaluated over a grid of targets in the bench; not supported here")
        experiment, extra = methods.experiment_of(spec["experiment"], method)
        scores[name] = []
        for run_seed in SEEDS:
            overrides = {**methods.combo_budget(task, condition, run_seed, {}), **extra}
            result = run_pipeline(
                experiment, overrides, progress=False, evaluate=False, register=False
            )
            if not all(stage.cached for stage in result.stages.values()):
                sys.exit(
                    f"{task} {condition} seed {run_seed} {name}: not in the stage cache "
                    f"under $D2T2_HOME - run benchmarks/methods.py first"
                )
            metrics = evaluate_bundle(
                result.bundle_path,
                episodes=episodes,
                num_envs=50,
                seed=seed + episodes * run_seed,
                progress=False,
            ).metrics
            scores[name].append(metrics["success_rate"])
            print(f"{name} seed {run_seed}: {metrics['success_rate']:.3f}", flush=True)
    print(f"success rate over {episodes} episodes per seed (evaluation seed {seed}):")
    for name, values in scores.items():
        print(f"  {name}: {mean_se(values)}  per seed {np.round(values, 3).tolist()}")
    if len(names) == 2:
        diff = np.asarray(scores[names[1]]) - np.asarray(scores[names[0]])
        print(
            f"  {names[1]} - {names[0]}, paired: {mean_se(diff)}  per seed "
            f"{np.round(diff, 3).tolist()}"
        )


if __name__ == "__main__":
    main()
