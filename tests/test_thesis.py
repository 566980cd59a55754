"""The paper's thesis on the smallest stochastic task (issue 4): on ``gambling``, DT conditioned on
the top dataset return takes the gamble, while value-guided methods take the sure reward.

The paper's own D2T2 (Algorithm 2) is behaviour cloning in the limit (docs/methods.md), so the
test asserts that instead: D2T2-n gambles at the first decision as often as BC does, within
``BC_TOLERANCE``. Ours, ``d2t2-steer-n``, takes the sure action at every decision on seeds 0-2.

The gambling MDP (:mod:`d2t2.envs.gambling`, each choice visible in the next state, its result
paid but not shown): three decisions, each a sure +1 or a 50/50 gamble of +5 / -15; the optimum is
3 (always sure), the top dataset return 15 comes only from winning three gambles. Budgets are
tiny but the evidence behind them is in docs/methods.md ("The thesis test"): every assertion
held on seeds 0, 1 and 2.
"""

from __future__ import annotations

import numpy as np
import pytest

from d2t2.envs.gambling import CHOICES, SURE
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
    "stages.guidance.trainer.max_steps": 600,
    "stages.guidance.params.lr": 0.001,
    "stages.guidance.params.warmup_steps": 50,
    "evaluation.episodes": EPISODES,
}
#: |P_d2t2-n(gamble at s0) - P_bc(gamble at s0)| over 40 episodes each: two binomial standard
#: errors of ~0.08 at p = 0.5, about 2 sigma of their difference, plus the networks' own noise
BC_TOLERANCE = 0.25
STEERING_SEEDS = (0, 1, 2)


def gamble_frequency(traces) -> float:
    """The share of decisions at which the policy gambled, read off the pending-choice slots of
    the next observations."""
    pending = np.stack([np.asarray(t["observations"])[1 : STEPS + 1, STEPS + 2 :] for t in traces])
    return float((np.array(CHOICES)[pending.argmax(-1)] == "gamble").mean())


def first_decision_gambled(traces) -> float:
    names = [CHOICES[int(np.asarray(t["observations"])[1, STEPS + 2 :].argmax())] for t in traces]
    return float(np.mean([n == "gamble" for n in names]))


def _outcomes(home, runs) -> dict:
    out = {}
    for method, seed in runs:
        result = run_pipeline(
            f"gambling-{method}",
            {**BUDGET, "seed": seed, "data.seed": seed},
            home=home,
            progress=False,
            evaluate=False,
            register=False,
        )
        evaluation = evaluate_bundle(
            result.bundle_path, episodes=EPISODES, num_envs=10, seed=10_000, progress=False
        )
        out[method if seed == 0 else f"{method}@{seed}"] = {
            "first": first_decision_gambled(evaluation.traces),
            "all": gamble_frequency(evaluation.traces),
            "return": evaluation.metrics["return_mean"],
        }
    return out


# The baselines and ours are two fixtures in two xdist groups (pyproject's ``--dist
# loadgroup``): each is computed once, on one worker, and the two run side by side.
@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    """Every baseline on seed 0's data, sharing its value stage through one stage cache."""
    runs = [(m, 0) for m in ("dt", "vdt", "iql", "bc", "d2t2-n")]
    return _outcomes(tmp_path_factory.mktemp("thesis"), runs)


@pytest.fixture(scope="module")
def steering_outcomes(tmp_path_factory):
    runs = [("d2t2-steer-n", seed) for seed in STEERING_SEEDS]
    return _outcomes(tmp_path_factory.mktemp("thesis-steering"), runs)


baselines = pytest.mark.xdist_group("thesis-baselines")


@baselines
def test_dt_conditioned_on_the_top_return_gambles(outcomes):
    dt = outcomes["dt"]
    assert dt["first"] > 0.5 and dt["all"] > 0.5, dt
    assert dt["return"] < 0.0, dt  # gambling loses 5 a decision in expectation


@baselines
@pytest.mark.parametrize("method", ["vdt", "iql"])
def test_value_guided_methods_take_the_sure_action(outcomes, method):
    got, dt = outcomes[method], outcomes["dt"]
    assert got["first"] < 0.5 and got["all"] < 0.5, got
    assert abs(OPTIMUM - got["return"]) < abs(OPTIMUM - dt["return"]), (got, dt)


@baselines
def test_the_papers_d2t2_gambles_as_often_as_behaviour_cloning(outcomes):
    """Algorithm 2 trains the policy on g_zeta's prediction, a function of the history it
    already reads, so it converges to behaviour cloning (docs/methods.md, the proof)."""
    d2t2, bc = outcomes["d2t2-n"], outcomes["bc"]
    assert abs(d2t2["first"] - bc["first"]) <= BC_TOLERANCE, (d2t2, bc)


@pytest.mark.xdist_group("thesis-steering")
@pytest.mark.parametrize("seed", STEERING_SEEDS)
def test_the_steering_method_takes_the_sure_action_at_every_decision(steering_outcomes, seed):
    """Ours (docs/methods.md): among the targets g_zeta finds likely, the steering actor pursues
    the one whose action the critic values most, so it never gambles."""
    got = steering_outcomes["d2t2-steer-n" if seed == 0 else f"d2t2-steer-n@{seed}"]
    assert got["all"] == 0.0 and got["return"] == OPTIMUM, got


@pytest.mark.parametrize("state", ["choice", "outcome"])
def test_steering_targets_under_the_exact_value(state):
    """Eq. 4 with the exact optimal V on uniform-behaviour episodes: what G_t says about a_t.

    With ``state="choice"`` the target identifies the action: G_t is the very next state,
    (t+1, pending sure), exactly when a_t is sure, and a later state otherwise; the luck stays
    in the rewards. With ``state="outcome"`` a won gamble is the best state in sight, so G_t
    also points at lucky gambles: the labels carry the luck that misleads return conditioning
    (docs/methods.md, "The thesis on gambling")."""
    from d2t2.data.relabel import steering_indices
    from d2t2.envs.gambling import GamblingEnv

    env = GamblingEnv(state=state)
    slots = env.pending_slots
    rng = np.random.default_rng(0)
    gamma = 0.85
    lucky_targets = 0
    for episode in range(200):
        obs, _ = env.reset(seed=episode)
        observations, actions = [obs], []
        done = False
        while not done:
            actions.append(int(rng.integers(2)))
            obs, _, done, _, _ = env.step(actions[-1])
            observations.append(obs)

        def exact_value(o):  # the pending payout (its expectation) plus sure rewards to come
            t, pending = int(o[: STEPS + 2].argmax()), slots[int(o[STEPS + 2 :].argmax())]
            if t == STEPS + 1:
                return 0.0  # the terminal observation (eq. 4 scores it 0)
            payout = env.gamble_expectation if pending == "gamble" else env.outcome_reward(pending)
            return payout + (STEPS - t) * env.sure

        values = np.array([exact_value(o) for o in observations])
        targets = steering_indices(values, gamma)
        for t in range(STEPS):
            target = observations[targets[t]]
            pending = slots[int(target[STEPS + 2 :].argmax())]
            next_is_sure = targets[t] == t + 1 and pending == "sure"
            if state == "choice":
                assert next_is_sure == (actions[t] == SURE), (episode, t, actions)
            else:
                lucky_targets += pending == "won"
    if state == "outcome":
        assert lucky_targets > 0
