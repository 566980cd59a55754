"""Ours' actor settings, screened on trained stages (docs/methods.md, "Ties and the support on
FrozenLake").

    python benchmarks/diagnostics/steering_settings.py TASK CONDITION SEEDS SETTINGS [key=value ...]
        [--method d2t2-steer] [--quick]

    e.g. ... frozenlake 1.0 0,1,2,3,4 0:0.1,0.01:0.1,twin_margin=1,twin_margin=2

For each seed, trains (or loads from the stage cache under $D2T2_HOME, default /tmp/d2t2-bench)
``d2t2-steer-n`` (or ``--method``'s, one of ours) on the dataset of ``benchmarks/methods.py``
TASK / CONDITION as that script does, then evaluates the *same* bundle on that script's
evaluation episodes once per setting ``KEY=VALUE[:KEY=VALUE ...]`` (the experiment's
``actor:`` settings, docs/methods.md; the others the bundle's), or the positional
``q_margin:action_min_prob[:min_prob]`` of the measurements before issue 30 (``twin_margin`` 0
then; ``min_prob`` defaults to the bundle's), and prints the success rate (PointMaze: the
normalised score; Tailgate and gambling: the mean return) per seed and the mean over seeds. The
settings are applied at evaluation only, so the policy and g_zeta are the same for every
setting; the method's config values are what the stages were trained with. Extra
``key=value`` are pipeline overrides.

A seed trained here gets the same stages as the same seed in ``benchmarks/methods.py`` (a
stage's weights are a function of its cache key, docs/tracking.md). ``--quick``: ``--smoke``
budgets in a temporary folder (tests/test_benchmarks.py).
"""

import sys

from bench_setup import bench_methods, headline_score, quick_mode, use_bench_home

QUICK = quick_mode()
use_bench_home()
methods = bench_methods()

from d2t2.pipeline import run_pipeline  # noqa: E402


def actor_settings(item: str) -> dict:
    """The ``actor`` overrides of one setting: named (``twin_margin=1:q_margin=0``, the others
    the bundle's), or positional ``q_margin:action_min_prob[:min_prob]`` with ``twin_margin``
    0, the actor the measurements before issue 30 screened (``min_prob`` the bundle's unless
    given)."""
    if "=" in item:  # YAML's scalars: integers stay integers (``proposals``), names strings
        import yaml

        pairs = (pair.split("=", 1) for pair in item.split(":"))
        return {k: yaml.safe_load(v) for k, v in pairs}
    values = [float(x) for x in item.split(":")]
    out = {"q_margin": values[0], "action_min_prob": values[1], "twin_margin": 0.0}
    return out if len(values) < 3 else {**out, "min_prob": values[2]}


def main() -> None:
    args, method = sys.argv[1:], "d2t2-steer-n"
    if "--method" in args:
        at = args.index("--method")
        method = args[at + 1] if at + 1 < len(args) else ""
        del args[at : at + 2]
    if method not in ("d2t2-steer-n", "d2t2-steer"):
        sys.exit(
            f"--method {method}: the settings are ours' actor's; use d2t2-steer-n or d2t2-steer"
        )
    if len(args) < 4:
        sys.exit(__doc__.split("\n\n")[1])
    task, condition = args[0], args[1]
    seeds = [int(s) for s in args[2].split(",")]
    settings = args[3].split(",")
    overrides = dict(kv.split("=", 1) for kv in args[4:])
    spec = methods.TASKS[task]
    experiment, extra = methods.experiment_of(spec["experiment"], method)
    rows, crashes = {}, {}
    for seed in seeds:
        base = methods.combo_overrides(task, condition, seed, overrides)
        result = run_pipeline(
            experiment,
            {**base, **extra},
            smoke=QUICK,
            progress=False,
            evaluate=False,
            register=False,
        )
        rows[seed], crashes[seed] = {}, {}
        for setting in settings:
            actor = actor_settings(setting)
            metrics = methods.evaluate_combo(result.bundle_path, task, seed, QUICK, actor=actor)
            rows[seed][setting] = round(metrics.metrics[headline_score(task)], 3)
            if "crash_rate" in metrics.metrics:  # Tailgate
                crashes[seed][setting] = round(metrics.metrics["crash_rate"], 3)
        print(f"{task} {condition} seed {seed}: {rows[seed]} crashes {crashes[seed]}", flush=True)
    columns = list(next(iter(rows.values())))
    print("actor setting | " + " | ".join(columns))
    means = [sum(rows[s][c] for s in rows) / len(rows) for c in columns]
    print(f"mean over {len(rows)} seeds | " + " | ".join(f"{m:.3f}" for m in means))
    if any(crashes.values()):
        rates = [sum(crashes[s][c] for s in crashes) / len(crashes) for c in columns]
        print(f"crash rate over {len(rows)} seeds | " + " | ".join(f"{r:.3f}" for r in rates))


if __name__ == "__main__":
    main()
