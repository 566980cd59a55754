"""Issue 30 item 3: the value stage's settings that differed between tasks come from rules on the
data and the config (ValueStage.settings_from_data), and the rules give every task the setting
its YAML used to state."""

from __future__ import annotations

import pytest

from d2t2.config import load_experiment
from d2t2.methods import METHODS
from d2t2.pipeline.dataset import prepare_data
from d2t2.pipeline.stage_runner import stage_params

#: what conf/experiment/TASK.yaml stated before issue 30 (None: the key was not set)
STATED_BEFORE = {
    "frozenlake": {
        "beta": 10.0,
        "time_aware": True,
        "time_relabel": True,
        "return_min": 0.0,
        "return_max": 1.0,
    },
    "pointmaze": {"beta": 10.0, "time_aware": None, "time_relabel": None, "return_min": None},
    "tailgate": {"beta": 3.0, "time_aware": None, "time_relabel": None, "return_min": None},
    "gambling": {"beta": 3.0, "time_aware": None, "time_relabel": None, "return_min": None},
}
#: small datasets of each task (the rules read reward values and the return range only)
SMALL = {
    "frozenlake": {"data.episodes": 200},
    "pointmaze": {"data.episodes": 2, "data.recipe_params.ref_episodes": 1},
    "tailgate": {"data.episodes": 4, "data.recipe_params.ref_episodes": 1},
    "gambling": {"data.episodes": 20},
}


def value_params(task: str, overrides: dict | None = None) -> dict:
    cfg = load_experiment(f"{task}-iql", {**SMALL[task], **(overrides or {})})
    data = prepare_data(cfg)
    return stage_params("value", cfg, data.facts, METHODS["iql"], {})[0]


@pytest.mark.parametrize("task", sorted(STATED_BEFORE))
def test_the_rules_reproduce_what_each_tasks_config_stated(task):
    if task == "pointmaze":
        pytest.importorskip("gymnasium_robotics")
    params = value_params(task)
    for key, before in STATED_BEFORE[task].items():
        assert params.get(key) == before, key


def test_the_config_wins_over_a_rule_and_a_user_dataset_gets_the_same_rules():
    params = value_params(
        "frozenlake", {"stages.value.params.beta": 3.0, "stages.value.params.time_relabel": False}
    )
    assert params["beta"] == 3.0 and params["time_relabel"] is False and params["time_aware"]
    # a discounted critic on the same data: no time, no bounds; the 0/1 rewards keep beta 10
    params = value_params("frozenlake", {"stages.value.params.gamma": 0.99})
    assert params["beta"] == 10.0
    assert not {"time_aware", "time_relabel", "return_min", "return_max"} & set(params)


def policy_params(task: str, method: str) -> dict:
    cfg = load_experiment(f"{task}-{method}", SMALL[task])
    data = prepare_data(cfg)
    return stage_params("policy", cfg, data.facts, METHODS[method], {})[0]


@pytest.mark.parametrize("task", ["tailgate", "frozenlake"])
def test_ours_proposes_from_a_gaussian_head_on_continuous_actions_only(task):
    """issue 31: the policy's action loss is a rule - the likelihood of a Gaussian head for ours
    on continuous actions (its actor samples proposals from it), DT's squared error otherwise -
    and continuous stages record the bounds their actions are scaled from."""
    continuous = task == "tailgate"
    ours, bc = policy_params(task, "d2t2-steer-n"), policy_params(task, "bc")
    assert ours["action_loss"] == ("gaussian" if continuous else "mse")
    assert bc["action_loss"] == "mse"
    for params in (ours, bc, value_params(task)):
        if continuous:  # Tailgate's accelerations are the env's [-1, 1] m/s^2
            assert (params["action_low"], params["action_high"]) == ([-1.0], [1.0])
        else:
            assert "action_low" not in params and "action_high" not in params
    cfg = load_experiment(f"{task}-d2t2-steer-n", {"stages.policy.params.action_loss": "mse"})
    params = stage_params("policy", cfg, prepare_data(cfg).facts, METHODS["d2t2-steer-n"], {})[0]
    assert params["action_loss"] == "mse"  # the config wins


def test_ours_critic_is_an_ensemble_of_five_and_iqls_keeps_its_twins():
    """issue 31: ours' actor reads its band from the critics' spread, so its value stage trains
    STEERING_CRITICS of them (a rule on the method); IQL's baseline stays IQL as written."""
    cfg = load_experiment("frozenlake-d2t2-steer-n", SMALL["frozenlake"])
    facts = prepare_data(cfg).facts
    assert stage_params("value", cfg, facts, METHODS["d2t2-steer-n"], {})[0]["n_critics"] == 5
    assert "n_critics" not in value_params("frozenlake")
    cfg = load_experiment(
        "frozenlake-d2t2-steer-n", {**SMALL["frozenlake"], "stages.value.params.n_critics": 2}
    )
    assert stage_params("value", cfg, facts, METHODS["d2t2-steer-n"], {})[0]["n_critics"] == 2
