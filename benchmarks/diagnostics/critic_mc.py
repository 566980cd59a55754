"""Does Tailgate's critic see the crashes its data contains? (issue 31 item 3, docs/results.md)

    python benchmarks/diagnostics/critic_mc.py [D_MARKS] [SEEDS] [key=value ...] [--quick]

For each d_mark (default 30,40,50) and seed (default 0-4) it loads the value stage of that
seed's dataset as ``benchmarks/methods.py`` trains it for IQL and ours (training it if it is
not cached under ``$D2T2_HOME``, default /tmp/d2t2-bench) and compares, at every step of the
dataset, the critic's Q(s_t, a_t) with the Monte Carlo return of the same action from the
same state: the discounted return the data's episode actually got after (s_t, a_t), with the
critic's gamma, plus gamma^(T - t) V(s_T) where the episode was cut by the time limit (the
critic bootstraps through time-limit cuts, so that is the quantity it estimates). Its
expectile (0.7) estimates an upper expectile of that return, not its mean, so Q is expected
to sit somewhat above it where the outcome is uncertain. Printed per d_mark (mean over the
seeds):

* ``corr``: the correlation of Q with the MC return over every step;
* ``Q - G`` on the steps of the episodes that ended without a crash and of those that crashed;
* ``before crash``: mean Q and mean MC return on the last ``NEAR`` steps before a crash
  (2 s of driving), where a critic that sees crashes must be low;
* ``AUC``: the probability that Q ranks a step within ``NEAR`` steps of a crash below a step
  of an episode that did not crash (0.5: blind to crashes, 1: perfect);
* ``lowest Q``: mean Q, mean MC return and the share of crashed episodes on the ``LOW`` share
  of steps with the lowest Q, crashed or not. "Before crash" selects steps by their outcome,
  so its MC return is the crash's, below the expectation from the same states even for an
  exact critic; this one selects them by Q alone, so a calibrated critic's Q matches G there.

Extra ``key=value`` are pipeline overrides (e.g. ``stages.value.trainer.max_steps=2000``).
Writes ``benchmarks/results/critic_mc_tailgate.json``. ``--quick``: ``--smoke`` budgets in a
temporary folder, d_mark 30 and seed 0 only (tests/test_benchmarks.py).
"""

import argparse
import sys
from pathlib import Path

from bench_setup import bench_methods, quick_mode, use_bench_home

QUICK = quick_mode()
use_bench_home()
methods = bench_methods()
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from bench_output import write_result  # noqa: E402
from d2t2.data.sources import load_trajectories  # noqa: E402
from d2t2.pipeline import run_pipeline  # noqa: E402

#: steps before a crash counted as "near" it (8 steps of 0.25 s)
NEAR = 8
#: the share of steps with the lowest Q whose calibration is checked
LOW = 0.05


def mc_returns(store, gamma: float, final_value: np.ndarray) -> np.ndarray:
    """G_t = sum_k gamma^k r_{t+k} to the episode's end, + gamma^(T-t) V(s_T) where the time
    limit cut it (N,)."""
    out = np.zeros(store.num_steps)
    cut = ~store.terminations[store.episode_ends]
    for e, (start, end) in enumerate(
        zip(store.episode_starts[:-1], store.episode_starts[1:], strict=True)
    ):
        g = float(final_value[e]) if cut[e] else 0.0
        for t in range(end - 1, start - 1, -1):
            g = float(store.rewards[t]) + gamma * g
            out[t] = g
    return out


def auc(low: np.ndarray, high: np.ndarray) -> float:
    """P(a value of ``low`` < one of ``high``), ties counted half: the ROC AUC of telling
    ``high`` (label 1) from ``low`` by the value."""
    import torch
    from torchmetrics.functional.classification import binary_auroc

    scores = torch.from_numpy(np.concatenate([low, high]))
    labels = torch.cat([torch.zeros(len(low)), torch.ones(len(high))]).long()
    return float(binary_auroc(scores, labels))


def check(d_mark: str, seed: int, user: dict) -> dict:
    overrides = methods.combo_overrides("tailgate", d_mark, seed, user)
    result = run_pipeline(
        "tailgate-iql", overrides, smoke=QUICK, progress=False, evaluate=False, register=False
    )
    stage = result.stages["value"].module
    store = load_trajectories(result.dataset_id)
    labels = stage.compute_labels(store)
    q = labels["q_value"].astype(np.float64)
    g = mc_returns(store, float(stage.hparams.gamma), labels["final_value"])
    crashed_episode = store.terminations[store.episode_ends]
    crashed = crashed_episode[store.episode_index]
    to_end = store.episode_lengths[store.episode_index] - 1 - store.timesteps
    near = crashed & (to_end < NEAR)
    safe = ~crashed
    lowest = q <= np.quantile(q, LOW)
    return {
        "d_mark": float(d_mark),
        "seed": seed,
        "crash_episodes": float(crashed_episode.mean()),
        "corr": float(np.corrcoef(q, g)[0, 1]),
        "bias_safe": float((q - g)[safe].mean()),
        "bias_crash": float((q - g)[crashed].mean()) if crashed.any() else float("nan"),
        "q_near_crash": float(q[near].mean()) if near.any() else float("nan"),
        "g_near_crash": float(g[near].mean()) if near.any() else float("nan"),
        "q_safe": float(q[safe].mean()),
        "auc": auc(q[near], q[safe]) if near.any() and safe.any() else float("nan"),
        "bias_all": float((q - g).mean()),
        "q_lowest": float(q[lowest].mean()),
        "g_lowest": float(g[lowest].mean()),
        "crashed_lowest": float(crashed[lowest].mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("d_marks", nargs="?", default="30,40,50")
    parser.add_argument("seeds", nargs="?", default="0,1,2,3,4")
    parser.add_argument("overrides", nargs="*", help="pipeline overrides key=value")
    parser.add_argument("--out", help="the JSON file (default benchmarks/results/...)")
    args = parser.parse_args()
    args.quick = QUICK
    user = dict(a.split("=", 1) for a in args.overrides)
    d_marks = ["30"] if QUICK else args.d_marks.split(",")
    seeds = [0] if QUICK else [int(s) for s in args.seeds.split(",")]
    rows = [check(d, s, user) for d in d_marks for s in seeds]
    print(
        "\n| d_mark | seeds | crash episodes | corr(Q, G) | Q - G, no crash | Q - G, crash | "
        f"Q / G, last {NEAR} steps before a crash | Q, no crash | AUC | Q - G, every step | "
        f"Q / G / crashed, the {LOW:.0%} lowest Q |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    summary = []
    for d in d_marks:
        mine = [r for r in rows if r["d_mark"] == float(d)]
        mean = {k: float(np.nanmean([r[k] for r in mine])) for k in mine[0] if k != "seed"}
        summary.append({**mean, "seeds": [r["seed"] for r in mine]})
        print(
            f"| {d} | {len(mine)} | {mean['crash_episodes']:.1%} | {mean['corr']:.3f} | "
            f"{mean['bias_safe']:+.3f} | {mean['bias_crash']:+.3f} | "
            f"{mean['q_near_crash']:.3f} / {mean['g_near_crash']:.3f} | {mean['q_safe']:.3f} | "
            f"{mean['auc']:.3f} | {mean['bias_all']:+.3f} | {mean['q_lowest']:.3f} / "
            f"{mean['g_lowest']:.3f} / {mean['crashed_lowest']:.0%} |"
        )
    write_result(
        {"overrides": user, "near_steps": NEAR, "low_share": LOW, "rows": rows, "summary": summary},
        "critic_mc_tailgate.json",
        args,
    )


if __name__ == "__main__":
    main()
