"""Every method side by side on the same data and seeds (issue 9; docs/results.md).

    python benchmarks/methods.py run TASK [--conditions ...] [--seeds 0,1,2,3,4] [--workers 2]
    python benchmarks/methods.py report TASK [--paired METHOD] [--seeds 0,1,2,3,4] [--methods ...]

``run`` trains and evaluates, for every condition of TASK (FrozenLake's p, Tailgate's d_mark,
PointMaze's maze) and every seed, each method on *one* dataset made with that seed: BC, DT
(evaluated twice: DT(m) at the dataset's top return, DT(t) at the best of a grid of targets on
the evaluation env itself), VDT, IQL, D2T2-n and D2T2 as configured (the policy trained on g_zeta's
predictions, Algorithm 2), and D2T2-n(h) / D2T2(h), the same pipelines with the policy trained
on the hindsight steering targets G_t (eq. 4) / their VAE encoding instead (docs/methods.md). Stages
shared by methods (the value stage of VDT / IQL / D2T2, g_zeta of both D2T2s) are trained once
per (condition, seed) through the pipeline's stage cache. Each (condition, seed) is one process
(``--workers`` at a time, one torch thread each) and writes
``benchmarks/results/methods/TASK/<condition>-s<seed>.json`` as it finishes: an interrupted run
continues where it stopped.

``report`` reads those files and writes the table (mean +- s.e. over seeds of each seed's mean,
next to the data's own quality and, on FrozenLake, the exact optimum), a plot
``docs/results_TASK.png`` and ``benchmarks/results/methods_TASK.json``; ``--paired METHOD`` adds
METHOD minus every other method, seed by seed (mean +- s.e. of the differences).

Every method runs as ``d2t2 run TASK-METHOD`` does, at the experiment's defaults: the bench
changes only the seed, the condition (and the dataset it names: the weak and mixture recipes'
settings, PointMaze's env) and the evaluation episodes. So every figure in docs/results.md is
what a user's ``d2t2 run`` gets. ``--set KEY=VALUE`` screens a variant (with
``D2T2_BENCH_RESULTS`` pointing elsewhere); ``--quick`` runs every method on one seed at
``--smoke`` budgets in a temporary folder, in seconds (tests/test_benchmarks.py).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: where the result files go (a screening run can point elsewhere: D2T2_BENCH_RESULTS)
RESULTS = Path(os.environ.get("D2T2_BENCH_RESULTS", ROOT / "benchmarks" / "results"))

#: table label -> (method of d2t2.methods, evaluation); DT is evaluated twice
METHODS = {
    "BC": ("bc", "plain"),
    "DT(m)": ("dt", "plain"),
    "DT(t)": ("dt", "grid"),
    "VDT": ("vdt", "plain"),
    "IQL": ("iql", "plain"),
    "D2T2-n": ("d2t2-n", "plain"),
    "D2T2": ("d2t2", "plain"),
    "D2T2-n(h)": ("d2t2-n-h", "plain"),
    "D2T2(h)": ("d2t2-h", "plain"),
    # ours (issue 16, docs/methods.md)
    "D2T2-steer-n": ("d2t2-steer-n", "plain"),
    "D2T2-steer": ("d2t2-steer", "plain"),
}


def experiment_of(task_experiment: str, method: str) -> tuple[str, dict]:
    """The experiment (and overrides) that runs ``method`` on a task: its ``TASK-METHOD``
    config, or for a diagnostic method the task's D2T2 config with ``method=`` set."""
    from d2t2.methods import METHODS as TABLE

    if TABLE[method].diagnostic:
        return f"{task_experiment}-d2t2", {"method": method}
    return f"{task_experiment}-{method}", {}


#: DT(t)'s grid, as fractions of the dataset's top return (the best is reported).
RTG_FRACTIONS = (0.25, 0.5, 0.75, 1.0, 1.25)

#: FrozenLake's recipe tables decide differences of 0.01-0.05 in success rate, where 100
#: episodes' standard error is ~0.04 per seed; 300 bring it to ~0.025 (issue 30's targets)
EPISODES_RECIPES = 300

TASKS = {
    "frozenlake": {
        "experiment": "frozenlake",
        "key": "data.recipe_params.p",
        "title": "p (intended-move probability)",
        "conditions": ["0.33", "0.5", "0.6", "0.7", "0.8", "1.0"],
        "extra": lambda c: {},
        "episodes": 100,
        "num_envs": 10,
        "metrics": ("return_mean", "success_rate", "pct_optimal"),
    },
    # the same task from a *weak* behaviour: Q-learning stopped after 20 sweeps, so that the
    # greedy behaviour (BC's ceiling) is far from the optimum (docs/results.md)
    "frozenlake-weak": {
        "experiment": "frozenlake",
        "key": "data.recipe_params.p",
        "title": "p (intended-move probability), Q-learning 20 sweeps",
        "conditions": ["0.6", "0.8"],
        "extra": lambda c: {"data.recipe_params.q_sweeps": 20},
        "episodes": EPISODES_RECIPES,
        "num_envs": 10,
        "metrics": ("return_mean", "success_rate", "pct_optimal"),
    },
    # issue 16: 80% of the episodes follow a risky shortest path that is sometimes lucky, the
    # rest the exact optimal policy, both epsilon-greedy (0.1); 2000 episodes
    "frozenlake-mixture": {
        "experiment": "frozenlake",
        "key": "data.recipe_params.p",
        "title": "p (intended-move probability), mixture of a risky and a good policy",
        "conditions": ["0.6"],
        "extra": lambda c: {
            "data.recipe_params.behaviour": "mixture",
            "data.recipe_params.epsilon": 0.1,
            "data.episodes": 2000,
        },
        "episodes": EPISODES_RECIPES,
        "num_envs": 10,
        "metrics": ("return_mean", "success_rate", "pct_optimal"),
    },
    # issue 30: the same mixture with the good policy the best *stationary* one (0.7245 of the
    # optimum's 0.822 at p = 0.6): reaching the optimum needs improving on the data's best
    "frozenlake-stationary": {
        "experiment": "frozenlake",
        "key": "data.recipe_params.p",
        "title": "p (intended-move probability), mixture of a risky and a stationary policy",
        "conditions": ["0.6"],
        "extra": lambda c: {
            "data.recipe_params.behaviour": "mixture",
            "data.recipe_params.good": "stationary",
            "data.recipe_params.epsilon": 0.1,
            "data.episodes": 2000,
        },
        "episodes": EPISODES_RECIPES,
        "num_envs": 10,
        "metrics": ("return_mean", "success_rate", "pct_optimal"),
    },
    # the thesis task (docs/methods.md): the sure action at every decision is optimal
    "gambling": {
        "experiment": "gambling",
        "key": "data.recipe_params.state",
        "title": "state",
        "conditions": ["choice", "outcome"],
        "extra": lambda c: {},
        "episodes": 40,
        "num_envs": 10,
        "metrics": ("return_mean", "gamble_rate", "all_sure"),
    },
    "tailgate": {
        "experiment": "tailgate",
        "key": "data.recipe_params.d_mark",
        "title": "d_mark (m)",
        "conditions": ["30", "40", "50"],
        "extra": lambda c: {},
        "episodes": 100,
        "num_envs": 10,
        "metrics": ("return_mean", "crash_rate"),
    },
    "pointmaze": {
        "experiment": "pointmaze",
        "key": "data.recipe_params.maze",
        "title": "maze",
        "conditions": ["umaze", "medium", "large"],
        # the env is not derived from the data's maze: name it (docs/results.md)
        "extra": lambda c: {
            "env.id": f"PointMaze_{ {'umaze': 'UMaze', 'medium': 'Medium', 'large': 'Large'}[c] }-v3",
        },
        "episodes": 50,
        "num_envs": 25,
        "metrics": ("return_mean", "normalized_score_mean", "success_rate"),
    },
}


def combo_path(task: str, condition: str, seed: int) -> Path:
    return RESULTS / "methods" / task / f"{condition}-s{seed}.json"


def recipe_facts(dataset_id: str) -> dict:
    """What the recipe wrote about its dataset (e.g. FrozenLake's exact greedy-behaviour and
    optimal success probabilities), without its episode statistics."""
    import minari

    meta = minari.load_dataset(dataset_id).storage.metadata
    facts = json.loads(meta.get("d2t2_recipe") or "{}")
    facts.pop("stats", None)
    return facts


def backfill_recipe(row: dict, home: Path) -> dict:
    """``recipe`` for result files written before it was recorded: the facts of the dataset
    the row's config names (the same id the pipeline made it under)."""
    if "recipe" in row:
        return row["recipe"]
    overrides = row.get("overrides", row.get("budget", {}))
    os.environ.setdefault("MINARI_DATASETS_PATH", str(home / "minari"))
    from d2t2.config import load_experiment
    from d2t2.pipeline import recipe_dataset_id

    experiment = TASKS[row["task"]]["experiment"]
    data = load_experiment(f"{experiment}-bc", overrides).data
    try:
        return recipe_facts(recipe_dataset_id(data))
    except Exception:  # the dataset is not under this home: no recipe facts for the row
        return {}


def combo_overrides(task: str, condition: str, seed: int, overrides: dict) -> dict:
    """What the bench changes in every method's ``TASK-METHOD`` experiment on (condition, seed):
    the condition (and the dataset it names), the seeds, then ``overrides`` (``--set``, for
    screening; none in the tables)."""
    spec = TASKS[task]
    return {
        spec["key"]: condition,
        **spec["extra"](condition),
        "seed": seed,
        "data.seed": seed,
        **overrides,
    }


def evaluate_combo(bundle_path, task: str, seed: int, quick: bool = False, **kwargs):
    """``bundle_path`` on the task's evaluation episodes of ``seed`` (the same for every
    method); ``quick``: two of them."""
    from d2t2.evaluation import evaluate_bundle

    spec = TASKS[task]
    return evaluate_bundle(
        bundle_path,
        episodes=2 if quick else spec["episodes"],
        num_envs=2 if quick else spec["num_envs"],
        seed=10_000 + 1000 * seed,
        progress=False,
        **kwargs,
    )


def run_combo(
    task: str,
    condition: str,
    seed: int,
    methods: list[str],
    home: str,
    overrides: dict,
    update: bool = False,
    quick: bool = False,
) -> dict:
    """All methods on the dataset of (condition, seed); one JSON file. ``overrides`` (``--set``)
    apply to every method over its experiment's defaults. ``update``: replace only these
    methods' rows of the existing file, whose overrides must be these. ``quick``: ``--smoke``
    budgets and two evaluation episodes."""
    os.environ["D2T2_HOME"] = home
    os.environ.setdefault("MINARI_DATASETS_PATH", str(Path(home) / "minari"))
    os.environ.setdefault("MLFLOW_TRACKING_URI", f"sqlite:///{Path(home) / 'mlflow.db'}")
    import torch

    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    from d2t2.config.load import to_dict
    from d2t2.data.info import summarize
    from d2t2.data.sources import load_trajectories
    from d2t2.home import atomic_write_text, config_hash
    from d2t2.pipeline import run_pipeline

    spec = TASKS[task]
    base = combo_overrides(task, condition, seed, overrides)
    out: dict = {"task": task, "condition": condition, "seed": seed, "overrides": base}
    out["code"] = code_version()
    out["methods"] = {}
    data_summary = None
    for label in methods:
        method, evaluation = METHODS[label]
        experiment, extra = experiment_of(spec["experiment"], method)
        started = time.perf_counter()
        result = run_pipeline(
            experiment,
            {**base, **extra},
            smoke=quick,
            progress=False,
            evaluate=False,
            register=False,
        )
        trained = time.perf_counter() - started
        if data_summary is None:
            data_summary = summarize(load_trajectories(result.dataset_id))
            out["dataset_id"] = result.dataset_id
            out["recipe"] = recipe_facts(result.dataset_id)
            out["data"] = {
                k: data_summary[k]
                for k in ("episodes", "steps", "return_mean", "return_max", "length_mean")
            }
            for k in ("success_rate", "crash_rate"):
                if k in data_summary:
                    out["data"][k] = data_summary[k]
            if data_summary.get("ref_max_score") is not None:
                lo, hi = data_summary["ref_min_score"], data_summary["ref_max_score"]
                out["data"]["normalized_score_mean"] = (
                    100.0 * (data_summary["return_mean"] - lo) / (hi - lo)
                )
        grid = None
        if evaluation == "grid":
            top = data_summary["return_max"]
            grid = [round(f * top, 6) for f in RTG_FRACTIONS]
        evaluated = evaluate_combo(result.bundle_path, task, seed, quick, rtg_grid=grid)
        if task == "gambling":
            evaluated.metrics.update(gambling_decisions(evaluated.traces, condition))
        out["methods"][label] = {
            "metrics": evaluated.metrics,
            "grid": evaluated.grid,
            "experiment": experiment,
            # the resolved config it ran with (its defaults may change between runs)
            "config_digest": config_hash(to_dict(result.config)),
            "stages_trained": [n for n, r in result.stages.items() if not r.cached],
            "train_s": trained,
            "eval_s": time.perf_counter() - started - trained,
        }
    path = combo_path(task, condition, seed)
    if update:
        out["methods"] = merged_rows(path, out)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(out, indent=2, default=float) + "\n")
    return out


def merged_rows(path: Path, out: dict) -> dict:
    """The method rows of the file at ``path`` with ``out``'s replacing theirs (``--update``)."""
    old = json.loads(path.read_text())
    before = old.get("overrides", old.get("budget"))
    if json.loads(json.dumps(before, default=float)) != json.loads(
        json.dumps(out["overrides"], default=float)
    ):
        raise ValueError(f"{path}: made with other overrides; rerun every method with --fresh")
    return {**old["methods"], **out["methods"]}


def code_version() -> str:
    """The checkout's commit (``+dirty`` with uncommitted changes), for the result files."""
    import subprocess

    def git(*args: str) -> str:
        done = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True)
        return done.stdout.strip() if done.returncode == 0 else ""

    commit = git("rev-parse", "--short", "HEAD") or "unknown"
    return commit + ("+dirty" if git("status", "--porcelain", "--untracked-files=no") else "")


def gambling_decisions(traces, state: str, steps: int = 3) -> dict:
    """The share of decisions gambled (``gamble_rate``), per decision, and ``all_sure`` = 1 when
    no episode gambled at any decision (read off the pending slot of the next observations)."""
    import numpy as np

    from d2t2.envs.gambling import CHOICES, OUTCOMES

    slots = (
        [CHOICES.index("gamble")]
        if state == "choice"
        else [OUTCOMES.index("won"), OUTCOMES.index("lost")]
    )
    pending = np.stack(
        [np.asarray(t["observations"])[1 : steps + 1, steps + 2 :] for t in traces]
    ).argmax(-1)
    gambled = np.isin(pending, slots)
    return {
        "gamble_rate": float(gambled.mean()),
        "gambled_per_decision": gambled.mean(0).round(3).tolist(),
        "all_sure": float(not gambled.any()),
    }


def parse_sets(pairs: list[str]) -> dict:
    """``--set key=value`` pairs; values are parsed as YAML (numbers, booleans, lists)."""
    import yaml

    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            sys.exit(f"--set {pair!r}: expected KEY=VALUE, e.g. stages.value.params.expectile=0.5")
        out[key] = yaml.safe_load(value)
    return out


def cmd_run(args) -> None:
    global RESULTS
    spec = TASKS[args.task]
    conditions = args.conditions.split(",") if args.conditions else spec["conditions"]
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.quick:  # one (condition, seed) at smoke budgets, in a folder of its own
        import tempfile

        conditions, seeds, args.workers = conditions[:1], seeds[:1], 1
        args.home = tempfile.mkdtemp(prefix="d2t2-bench-quick-")
        if "D2T2_BENCH_RESULTS" not in os.environ:
            RESULTS = Path(args.home) / "results"
    methods = args.methods.split(",") if args.methods else list(METHODS)
    overrides = parse_sets(args.set)
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        sys.exit(f"unknown method(s) {unknown}; choose from {list(METHODS)}")
    if args.update and args.fresh:
        sys.exit("--update keeps the other methods' rows, --fresh reruns everything: choose one")

    def wanted(path: Path) -> bool:
        return path.is_file() if args.update else args.fresh or not path.is_file()

    todo = [(c, s) for c in conditions for s in seeds if wanted(combo_path(args.task, c, s))]
    print(f"{args.task}: {len(todo)} of {len(conditions) * len(seeds)} (condition, seed) to run")
    started = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        futures = {
            pool.submit(
                run_combo,
                args.task,
                c,
                s,
                methods,
                str(Path(args.home).resolve()),
                overrides,
                args.update,
                args.quick,
            ): (c, s)
            for c, s in todo
        }
        for i, future in enumerate(as_completed(futures), 1):
            c, s = futures[future]
            try:
                row = future.result()
            except Exception as exc:  # one failed combination must not stop the others
                print(f"[{i}/{len(todo)}] {spec['key']}={c} seed {s}: FAILED {exc!r}", flush=True)
                continue
            cells = ", ".join(
                f"{m} {v['metrics'][spec['metrics'][0]]:.3g}" for m, v in row["methods"].items()
            )
            print(
                f"[{i}/{len(todo)}] {c} s{s} ({time.perf_counter() - started:.0f}s): {cells}",
                flush=True,
            )
    print(f"wall time {time.perf_counter() - started:.0f} s")


def cmd_report(args) -> None:
    from d2t2.evaluation.metrics import mean_se

    spec = TASKS[args.task]
    files = sorted((RESULTS / "methods" / args.task).glob("*.json"))
    if not files:
        sys.exit(f"no results under {RESULTS / 'methods' / args.task}: run `run {args.task}` first")
    rows = [json.loads(f.read_text()) for f in files]
    if args.seeds:  # e.g. the seeds one run made, where older files hold more
        wanted_seeds = {int(s) for s in args.seeds.split(",")}
        rows = [r for r in rows if r["seed"] in wanted_seeds]
    conditions = [c for c in spec["conditions"] if any(r["condition"] == c for r in rows)]
    methods = [m for m in METHODS if any(m in r["methods"] for r in rows)]
    if args.methods:
        methods = [m for m in methods if m in args.methods.split(",")]
    summary: dict = {"task": args.task, "key": spec["key"], "conditions": {}}
    for c in conditions:
        at = [r for r in rows if r["condition"] == c]
        cell: dict = {"seeds": sorted(r["seed"] for r in at), "methods": {}, "data": {}}
        for metric in ("return_mean", "success_rate", "crash_rate", "normalized_score_mean"):
            vals = [r["data"][metric] for r in at if metric in r["data"]]
            if vals:
                cell["data"][metric] = mean_se(vals)
        for m in methods:
            cell["methods"][m] = {}
            for metric in spec["metrics"] + ("train_s",):
                if metric == "train_s":
                    vals = [r["methods"][m]["train_s"] for r in at if m in r["methods"]]
                else:
                    vals = [
                        r["methods"][m]["metrics"][metric]
                        for r in at
                        if m in r["methods"] and metric in r["methods"][m]["metrics"]
                    ]
                if vals:
                    cell["methods"][m][metric] = mean_se(vals)
            per_step = [eval_ms_per_step(r["methods"][m]) for r in at if m in r["methods"]]
            per_step = [v for v in per_step if v is not None]
            if per_step:
                cell["methods"][m]["eval_ms_per_step"] = mean_se(per_step)
        greedy = [backfill_recipe(r, Path(args.home)).get("greedy_success") for r in at]
        if all(g is not None for g in greedy):
            cell["data"]["greedy_success"] = mean_se(greedy)
        optimum = [
            r["methods"][m]["metrics"].get("optimal_success") for r in at for m in r["methods"]
        ]
        optimum = [o for o in optimum if o is not None]
        if optimum:
            cell["optimal_success"] = optimum[0]
            opt = optimum[0]
            data_success = [r["data"]["success_rate"] for r in at if "success_rate" in r["data"]]
            if data_success:
                cell["data"]["pct_optimal"] = mean_se([100.0 * x / opt for x in data_success])
            if all(g is not None for g in greedy):
                cell["data"]["greedy_pct_optimal"] = mean_se([100.0 * g / opt for g in greedy])
        pipeline_s = [sum(v["train_s"] + v["eval_s"] for v in r["methods"].values()) for r in at]
        cell["all_methods_wall_s"] = mean_se(pipeline_s)
        summary["conditions"][c] = cell

    def fmt(pair, scale=1.0, digits=3):
        mean, se = pair
        return f"{scale * mean:.{digits}g} ± {scale * se:.2g}"

    for metric in spec["metrics"]:
        print(f"\n### {args.task}: {metric} (mean ± s.e. over seeds)\n")
        header = [spec["title"]] + methods + ["data"]
        if metric == "success_rate" and args.task.startswith("frozenlake"):
            header += ["greedy behaviour (exact)", "optimum (exact)"]
        if metric == "pct_optimal":
            header.append("greedy behaviour (exact)")
        print("| " + " | ".join(header) + " |")
        print("|" + "---|" * len(header))
        for c in conditions:
            cell = summary["conditions"][c]
            line = [f"{c} (n={len(cell['seeds'])})"]
            line += [
                fmt(cell["methods"][m][metric]) if metric in cell["methods"][m] else "-"
                for m in methods
            ]
            line.append(fmt(cell["data"][metric]) if metric in cell["data"] else "-")
            if metric == "success_rate" and args.task.startswith("frozenlake"):
                greedy = cell["data"].get("greedy_success")
                line.append(fmt(greedy) if greedy else "-")
                line.append(f"{cell.get('optimal_success', float('nan')):.3f}")
            if metric == "pct_optimal":
                greedy = cell["data"].get("greedy_pct_optimal")
                line.append(fmt(greedy) if greedy else "-")
            print("| " + " | ".join(line) + " |")
    print(f"\n### {args.task}: evaluation ms per env step (mean ± s.e. over seeds)\n")
    print("| " + " | ".join([spec["title"], *methods]) + " |")
    print("|" + "---|" * (len(methods) + 1))
    for c in conditions:
        cell = summary["conditions"][c]
        line = [c] + [
            fmt(cell["methods"][m]["eval_ms_per_step"])
            if "eval_ms_per_step" in cell["methods"][m]
            else "-"
            for m in methods
        ]
        print("| " + " | ".join(line) + " |")
    if args.paired:
        print_paired(args.task, args.paired, rows, conditions, methods)
    for against in args.against:
        print_against(args.task, Path(against), rows, conditions, methods)
    print()
    out = RESULTS / f"methods_{args.task}.json"
    out.write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {out.relative_to(ROOT) if out.is_relative_to(ROOT) else out}")
    plot(args.task, summary, conditions, methods)


def eval_ms_per_step(row: dict) -> float | None:
    """A method's evaluation wall time per env step (ms): ``eval_s`` over episodes x mean
    length; None where the row lacks them (a grid of targets, older files)."""
    metrics = row.get("metrics", {})
    steps = metrics.get("episodes", 0) * metrics.get("length_mean", 0)
    return 1e3 * row["eval_s"] / steps if "eval_s" in row and steps else None


def print_paired(task: str, ours: str, rows: list, conditions: list[str], methods: list[str]):
    """``ours`` minus every other method, seed by seed on the seeds both ran: mean +- s.e. of
    the differences and the number of seeds where ``ours`` is above, per condition and metric."""
    from d2t2.evaluation.metrics import mean_se

    if ours not in methods:
        sys.exit(f"--paired {ours}: not in these results (methods: {', '.join(methods)})")
    others = [m for m in methods if m != ours]
    for metric in TASKS[task]["metrics"]:
        print(f"\n### {task}: {metric}, {ours} minus each method (paired over seeds)\n")
        print("| " + " | ".join([TASKS[task]["title"], *others]) + " |")
        print("|" + "---|" * (len(others) + 1))
        for c in conditions:
            line = [c]
            for m in others:
                diffs = [
                    r["methods"][ours]["metrics"][metric] - r["methods"][m]["metrics"][metric]
                    for r in rows
                    if r["condition"] == c
                    and metric in r["methods"].get(ours, {}).get("metrics", {})
                    and metric in r["methods"].get(m, {}).get("metrics", {})
                ]
                if diffs:
                    mean, se = mean_se(diffs)
                    above = sum(d > 0 for d in diffs)
                    line.append(f"{mean:+.3g} ± {se:.2g} ({above} of {len(diffs)} above)")
                else:
                    line.append("-")
            print("| " + " | ".join(line) + " |")


#: metrics where lower is better (the rest: higher is better)
LOWER_IS_BETTER = {"crash_rate", "gamble_rate"}


def print_against(task: str, other: Path, rows: list, conditions: list[str], methods: list[str]):
    """These results against another results folder's (``--against``, e.g. the tables before a
    change of defaults), per condition, metric and method: both means +- s.e., the paired
    difference over the seeds both have, and whether this one is worse than the other by more
    than the other's standard error (``fell``); the other's files only for the seeds of
    ``rows``."""
    from d2t2.evaluation.metrics import mean_se

    files = sorted((other / "methods" / task).glob("*.json"))
    if not files:
        sys.exit(f"--against {other}: no results under {other / 'methods' / task}")
    # the same seeds as these rows (``report --seeds`` filters both sides)
    seeds = {r["seed"] for r in rows}
    before = {
        (r["condition"], r["seed"]): r
        for r in (json.loads(f.read_text()) for f in files)
        if r["seed"] in seeds
    }
    for metric in TASKS[task]["metrics"]:
        sign = -1.0 if metric in LOWER_IS_BETTER else 1.0
        print(f"\n### {task}: {metric}, these results against {other} (paired over seeds)\n")
        print("| condition | method | now | before | now - before (paired) | fell by > 1 s.e. |")
        print("|---|---|---|---|---|---|")
        for c in conditions:
            for m in methods:
                now = {
                    r["seed"]: r["methods"][m]["metrics"][metric]
                    for r in rows
                    if r["condition"] == c and metric in r["methods"].get(m, {}).get("metrics", {})
                }
                old = {
                    s: r["methods"][m]["metrics"][metric]
                    for (cc, s), r in before.items()
                    if cc == c and metric in r["methods"].get(m, {}).get("metrics", {})
                }
                if len(now) < 2 or len(old) < 2:
                    continue
                (a, a_se), (b, b_se) = mean_se(list(now.values())), mean_se(list(old.values()))
                common = sorted(set(now) & set(old))
                diff = "-"
                if len(common) > 1:
                    d, d_se = mean_se([now[s] - old[s] for s in common])
                    diff = f"{d:+.3g} ± {d_se:.2g}"
                fell = "yes" if sign * (a - b) < -b_se else "no"
                print(
                    f"| {c} | {m} | {a:.3g} ± {a_se:.2g} | {b:.3g} ± {b_se:.2g} | {diff} | {fell} |"
                )


def plot(task: str, summary: dict, conditions: list[str], methods: list[str]) -> None:
    """One panel per metric. Numeric conditions (p, d_mark) as lines over the condition, as the
    paper's Fig. 2; named ones (mazes) as grouped bars. The data's own figure in grey, and on
    FrozenLake the exact greedy behaviour (BC's ceiling) dashed and the optimum dotted."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    spec = TASKS[task]
    shown = [m for m in spec["metrics"] if m != "return_mean" or len(spec["metrics"]) < 3]
    fig = Figure(figsize=(5.0 * len(shown) + 1.6, 4.2), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(shown), squeeze=False)[0]
    numeric = len(conditions) > 1 and all(c.replace(".", "", 1).isdigit() for c in conditions)
    xs = [float(c) for c in conditions] if numeric else list(range(len(conditions)))
    width = 0.8 / (len(methods) + 1)

    def series(source: str, metric: str, name: str | None = None):
        pairs = []
        for c in conditions:
            cell = summary["conditions"][c]
            pairs.append(
                (cell["data"] if source == "data" else cell["methods"][source]).get(name or metric)
            )
        means = [p[0] if p else float("nan") for p in pairs]
        errs = [p[1] if p and p[1] == p[1] else 0.0 for p in pairs]
        return means, errs

    for ax, metric in zip(axes, shown, strict=True):
        for i, m in enumerate(methods + ["data"]):
            means, errs = series(m, metric)
            style = {"color": "black", "linestyle": ":", "alpha": 0.6} if m == "data" else {}
            if numeric:
                ax.errorbar(xs, means, yerr=errs, label=m, marker="o", ms=3, capsize=2, **style)
            else:
                offsets = [x - 0.4 + width * (i + 0.5) for x in xs]
                color = "lightgrey" if m == "data" else None
                ax.bar(offsets, means, width, yerr=errs, label=m, color=color, capsize=2)
        if task.startswith("frozenlake") and metric in ("success_rate", "pct_optimal"):
            name = "greedy_success" if metric == "success_rate" else "greedy_pct_optimal"
            means, _ = series("data", metric, name)
            ax.plot(xs, means, "k--", label="greedy behaviour (exact)")
            if metric == "success_rate":
                opt = [summary["conditions"][c].get("optimal_success") for c in conditions]
                ax.plot(xs, opt, "k:", lw=2, label="optimum (exact)")
        if not numeric:
            ax.set_xticks(xs, conditions)
        ax.set_xlabel(spec["title"])
        ax.set_ylabel(metric)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="center right", fontsize="small")
    fig.suptitle(f"{task}: mean ± s.e. over seeds (experiment defaults; docs/results.md)")
    fig.tight_layout(rect=(0, 0, 1 - 1.6 / (5.0 * len(shown) + 1.6), 1))
    # the default tables' plots live in docs/; a separate results folder keeps its own
    separate = "D2T2_BENCH_RESULTS" in os.environ
    path = (RESULTS if separate else ROOT / "docs") / f"results_{task}.png"
    fig.savefig(path, format="png")
    print(f"wrote {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="train and evaluate every method")
    run.add_argument("task", choices=sorted(TASKS))
    run.add_argument("--conditions", default=None, help="comma-separated; default: the task's")
    run.add_argument("--seeds", default="0,1,2,3,4")
    run.add_argument("--methods", default=None, help=f"comma-separated of {list(METHODS)}")
    run.add_argument("--workers", type=int, default=2)
    run.add_argument("--home", default="/tmp/d2t2-bench", help="stage cache, datasets, MLflow")
    run.add_argument("--fresh", action="store_true", help="rerun finished combinations too")
    run.add_argument(
        "--update",
        action="store_true",
        help="rerun --methods on the finished combinations only and replace their rows, keeping "
        "the other methods' (same budget only): for a change that touches only these methods",
    )
    run.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an override for every method over its experiment's defaults (repeatable; for screening "
        "a variant, with D2T2_BENCH_RESULTS pointing elsewhere)",
    )
    run.add_argument(
        "--quick",
        action="store_true",
        help="seconds: the first condition and seed, --smoke budgets, 2 evaluation episodes, "
        "in a temporary folder (results there too unless D2T2_BENCH_RESULTS is set)",
    )
    report = sub.add_parser("report", help="tables, plot and JSON from the results")
    report.add_argument("task", choices=sorted(TASKS))
    report.add_argument("--home", default="/tmp/d2t2-bench", help="where `run` made the datasets")
    report.add_argument("--seeds", help="comma-separated: only these seeds' files")
    report.add_argument("--methods", help="comma-separated: only these methods' rows")
    report.add_argument(
        "--paired",
        metavar="METHOD",
        help="also print METHOD minus every other method, paired seed by seed",
    )
    report.add_argument(
        "--against",
        action="append",
        default=[],
        metavar="RESULTS_DIR",
        help="also compare every method with another results folder's (repeatable), e.g. the "
        "tables before a change: both means, the paired difference, and whether it fell by more "
        "than the other's standard error",
    )
    args = parser.parse_args()
    (cmd_run if args.command == "run" else cmd_report)(args)


if __name__ == "__main__":
    main()
