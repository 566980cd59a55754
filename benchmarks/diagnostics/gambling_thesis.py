"""Which decisions each method gambles at on ``gambling`` (docs/methods.md, the thesis).

    python benchmarks/diagnostics/gambling_thesis.py [STATE] [SEEDS] [VARIANTS] [--quick]

STATE is the env's ``state`` (choice / outcome / step; default choice), SEEDS the pipeline
seeds (default 0,1,2), VARIANTS a comma-separated subset of the table below (default all). The
budgets are tests/test_thesis.py's; each variant is run through ``run_pipeline`` and evaluated on
40 greedy episodes (seed 10000); the printout is the share of episodes that gambled at each
decision and the mean return (optimum 3). Caches under $D2T2_HOME (default /tmp/d2t2-gambling).
``--quick``: ``--smoke`` budgets in a temporary folder, 4 episodes (tests/test_benchmarks.py).
"""

import os
import sys

from bench_setup import quick_mode

QUICK = quick_mode()
HOME = os.environ.setdefault("D2T2_HOME", "/tmp/d2t2-gambling")
os.environ.setdefault("MINARI_DATASETS_PATH", f"{HOME}/minari")
os.environ.setdefault("MLFLOW_TRACKING_URI", f"sqlite:///{HOME}/mlflow.db")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from d2t2.envs.gambling import CHOICES, OUTCOMES  # noqa: E402
from d2t2.evaluation import evaluate_bundle  # noqa: E402
from d2t2.pipeline import run_pipeline  # noqa: E402

torch.set_flush_denormal(True)
STEPS = 3
BUDGET = {
    "data.episodes": 1000,
    "stages.value.trainer.max_steps": 1000,
    "stages.value.params.expectile": 0.99,
    "stages.policy.trainer.max_steps": 600,
    "stages.policy.params.dropout": 0.0,
    "stages.policy.params.lr": 0.001,
    "stages.policy.params.warmup_steps": 50,
}
#: label -> (experiment, overrides); the hindsight variants are diagnostic methods run on the
#: task's D2T2 config (d2t2.methods)
VARIANTS = {
    "dt": ("dt", {}),
    "vdt": ("vdt", {}),
    "iql": ("iql", {}),
    "d2t2-n": ("d2t2-n", {}),
    "d2t2": ("d2t2", {}),
    "d2t2-n(h)": ("d2t2", {"method": "d2t2-n-h"}),
    "d2t2(h)": ("d2t2", {"method": "d2t2-h"}),
}


def main() -> None:
    state = sys.argv[1] if len(sys.argv) > 1 else "choice"
    seeds = [int(x) for x in (sys.argv[2] if len(sys.argv) > 2 else "0,1,2").split(",")]
    chosen = sys.argv[3].split(",") if len(sys.argv) > 3 else list(VARIANTS)
    gamble_slots = {
        "choice": [CHOICES.index("gamble")],
        "outcome": [OUTCOMES.index("won"), OUTCOMES.index("lost")],
    }
    if state not in gamble_slots:
        sys.exit("the step-only state does not show the choice: use choice or outcome")
    for seed in seeds:
        for name in chosen:
            method, extra = VARIANTS[name]
            budget = {} if QUICK else BUDGET
            overrides = {**budget, **extra, "seed": seed, "data.recipe_params.state": state}
            result = run_pipeline(
                f"gambling-{method}",
                overrides,
                smoke=QUICK,
                progress=False,
                evaluate=False,
                register=False,
            )
            episodes, envs = (4, 4) if QUICK else (40, 10)
            evaluation = evaluate_bundle(
                result.bundle_path, episodes=episodes, num_envs=envs, seed=10_000, progress=False
            )
            pending = np.stack(
                [
                    np.asarray(t["observations"])[1 : STEPS + 1, STEPS + 2 :]
                    for t in evaluation.traces
                ]
            ).argmax(-1)
            gambled = np.isin(pending, gamble_slots[state]).mean(0).round(2).tolist()
            ret = evaluation.metrics["return_mean"]
            print(f"{state} seed {seed} {name:10s} gambled at decisions {gambled} return {ret:.2f}")


if __name__ == "__main__":
    main()
