"""Are the bench's evaluation episodes enough to rank two methods? (docs/results.md, weak, PointMaze)

    python benchmarks/diagnostics/more_episodes.py TASK CONDITION METHODS [--episodes N]
        [--eval-seed S] [--seeds 0,1,2,3,4] [--set KEY=VALUE ...] [--quick]

    e.g. ... frozenlake-weak 0.6 IQL,D2T2-steer-n --episodes 1000

Loads, for each of SEEDS, the bundles ``benchmarks/methods.py`` trained for TASK / CONDITION and
each of METHODS (comma-separated, as the bench names them; ``--set`` the run's own overrides)
from the stage cache under ``$D2T2_HOME`` (default /tmp/d2t2-bench; it refuses to train: run
the bench first), evaluates each on N (default 1000) fresh episodes (evaluation seeds from S +
N x the run's seed; default S 50000, away from the bench's 10000-19099), and prints the task's
score (the success rate; PointMaze the normalised score, Tailgate and gambling the return) per
seed, mean +- standard error per method and, for two methods, the paired differences (second
minus first). DT(t) (a grid of targets) is not supported. ``--quick``: trains at ``--smoke``
budgets in a temporary folder instead of refusing (tests/test_benchmarks.py).
"""

import argparse
import sys

from bench_setup import bench_methods, headline_score, quick_mode, use_bench_home

QUICK = quick_mode()
use_bench_home()
methods = bench_methods()

import numpy as np  # noqa: E402

from d2t2.evaluation import evaluate_bundle  # noqa: E402
from d2t2.pipeline import run_pipeline  # noqa: E402


def mean_se(values) -> str:
    v = np.asarray(values)
    if len(v) < 2:  # one seed has no spread to report
        return f"{v.mean():.3f}"
    return f"{v.mean():.3f} ± {v.std(ddof=1) / len(v) ** 0.5:.3f}"


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("task", choices=sorted(methods.TASKS))
    parser.add_argument("condition")
    parser.add_argument("methods", help="comma-separated bench names, e.g. IQL,D2T2-steer-n")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--eval-seed", type=int, default=50_000)
    parser.add_argument("--seeds", default="0,1,2,3,4")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    if any("=" not in kv for kv in args.set):
        parser.error("--set takes KEY=VALUE")
    return args


def main() -> None:
    args = parse_args()
    task, names = args.task, args.methods.split(",")
    seeds = [int(s) for s in args.seeds.split(",")]
    overrides = dict(kv.split("=", 1) for kv in args.set)
    score = headline_score(task)
    spec = methods.TASKS[task]
    scores = {}
    for name in names:
        if name not in methods.METHODS:
            sys.exit(f"{name}: not a bench method (one of {', '.join(methods.METHODS)})")
        method, evaluation = methods.METHODS[name]
        if evaluation != "plain":
            sys.exit(f"{name}: evaluated over a grid of targets in the bench; not supported here")
        experiment, extra = methods.experiment_of(spec["experiment"], method)
        scores[name] = []
        for run_seed in seeds:
            budget = methods.combo_overrides(task, args.condition, run_seed, overrides)
            result = run_pipeline(
                experiment,
                {**budget, **extra},
                smoke=QUICK,
                progress=False,
                evaluate=False,
                register=False,
            )
            if not QUICK and not all(stage.cached for stage in result.stages.values()):
                sys.exit(
                    f"{task} {args.condition} seed {run_seed} {name}: not in the stage cache "
                    f"under $D2T2_HOME - run benchmarks/methods.py first (with the same --set)"
                )
            metrics = evaluate_bundle(
                result.bundle_path,
                episodes=args.episodes,
                num_envs=50,
                seed=args.eval_seed + args.episodes * run_seed,
                progress=False,
            ).metrics
            scores[name].append(metrics[score])
            print(f"{name} seed {run_seed}: {metrics[score]:.3f}", flush=True)
    print(f"{score} over {args.episodes} episodes per seed (evaluation seed {args.eval_seed}):")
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
