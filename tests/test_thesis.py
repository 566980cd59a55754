"""The paper's thesis on the smallest stochastic task (issue 4): on ``gambling``, DT conditioned on
the top dataset return takes the gamble, while value-guided methods take the sure reward.

The gambling MDP (:mod:`d2t2.envs.gambling`, outcomes visible in the state): three decisions,
each a sure +1 or a 50/50 gamble of +5 / -15; the optimum is 3 (always sure), the top dataset
return 15 comes only from winning three gambles. Budgets are tiny but the evidence behind them is
in docs/methods.md ("The thesis test"): every assertion held on seeds 0, 1 and 2.
"""

from __future__ import annotations

import numpy as np
import pytest

from d2t2.envs.gambling import OUTCOMES
from d2t2.evaluation import evaluate_bundle
from d2t2.pipeline import run_pipeline

STEPS = 3
OPTIMUM = 3.0  # steps * sure
EPISODES = 40
#: Small stages that still learn the task: the dataset is 1000 four-step episodes.
BUDGET = {
    "data.episodes": 1000,
    "stages.value.trainer.max_steps": 1000,
    "stages.value.params.expectile": 0.99,
    "stages.policy.trainer.max_steps": 600,
    "stages.policy.params.dropout": 0.0,
    "stages.policy.params.lr": 0.001,
    "stages.policy.params.warmup_steps": 50,
    "evaluation.episodes": EPISODES,
}


def gamble_frequency(traces) -> float:
    """The share of decisions at which the policy gambled, read off the revealed outcomes (the
    pending-outcome slots of the next observation: won / lost after a gamble)."""
    pending = np.stack([np.asarray(t["observations"])[1 : STEPS + 1, STEPS + 2 :] for t in traces])
    names = np.array(OUTCOMES)[pending.argmax(-1)]
    return float(np.isin(names, ("won", "lost")).mean())


def first_decision_gambled(traces) -> float:
    names = [OUTCOMES[int(np.asarray(t["observations"])[1, STEPS + 2 :].argmax())] for t in traces]
    return float(np.mean([n in ("won", "lost") for n in names]))


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    home = tmp_path_factory.mktemp("thesis")
    out = {}
    for method in ("dt", "vdt", "iql"):
        result = run_pipeline(
            f"gambling-{method}", BUDGET, home=home, progress=False, evaluate=False, register=False
        )
        evaluation = evaluate_bundle(
            result.bundle_path, episodes=EPISODES, num_envs=10, seed=10_000, progress=False
        )
        out[method] = {
            "first": first_decision_gambled(evaluation.traces),
            "all": gamble_frequency(evaluation.traces),
            "return": evaluation.metrics["return_mean"],
        }
    return out


def test_dt_conditioned_on_the_top_return_gambles(outcomes):
    dt = outcomes["dt"]
    assert dt["first"] > 0.5 and dt["all"] > 0.5, dt
    assert dt["return"] < 0.0, dt  # gambling loses 5 a decision in expectation


@pytest.mark.parametrize("method", ["vdt", "iql"])
def test_value_guided_methods_take_the_sure_action(outcomes, method):
    got, dt = outcomes[method], outcomes["dt"]
    assert got["first"] < 0.5 and got["all"] < 0.5, got
    assert abs(OPTIMUM - got["return"]) < abs(OPTIMUM - dt["return"]), (got, dt)
