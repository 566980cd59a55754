"""The task record (issue 29 item 4): every task d2t2 knows resolves to one record, the record
drives outcomes, optimum and plots, and evaluation/ and pipeline/ name no task themselves."""

from __future__ import annotations

import ast
import importlib.util
import io
import re
import tempfile
import tokenize
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import d2t2  # noqa: F401  (registers the d2t2/ environments)
from d2t2.envs import FROZENLAKE_ID, GAMBLING_ID, TAILGATE_ID
from d2t2.envs.make import make_env, make_env_fn
from d2t2.envs.outcomes import episode_outcome, outcome_rates
from d2t2.envs.tasks import TASKS, task_of
from d2t2.errors import ConfigError

SRC = Path(__file__).resolve().parents[1] / "src" / "d2t2"
D2T2_IDS = sorted(env_id for env_id in gym.registry if env_id.startswith("d2t2/"))
TASK_NAMES = re.compile(r"frozenlake|tailgate|pointmaze|gambling", re.IGNORECASE)


def test_the_records_are_one_per_task_and_unambiguous():
    names = [t.name for t in TASKS]
    assert len(set(names)) == len(names)
    keys = [k for t in TASKS for k in t.matches]
    assert len(set(keys)) == len(keys) and all(k == k.lower() for k in keys)
    for task in TASKS:
        assert task.rate == f"{task.counted}_rate"
        assert len({p.key for p in task.plots}) == len(task.plots)
    assert task_of(None) is None and task_of("Hopper-v5") is None


@pytest.mark.parametrize("env_id", [*D2T2_IDS, "PointMaze_UMaze-v3", "FrozenLake-v1"])
def test_every_env_resolves_to_a_record_whose_rate_outcome_rates_reports(env_id):
    task = task_of(env_id)
    assert task is not None
    rewards = [np.array([0.0, 1.0]), np.array([-1.0]), np.array([0.0] * 3)]
    terminated = np.array([True, True, False])
    rates = outcome_rates(env_id, rewards, terminated)
    assert set(rates) == {task.rate}
    outcomes = [episode_outcome(env_id, r, t) for r, t in zip(rewards, terminated, strict=True)]
    counted = [o == task.counted for o in outcomes]
    assert rates[task.rate] == pytest.approx(np.mean(counted))


def test_the_record_names_each_tasks_headline_rate():
    assert task_of(TAILGATE_ID).rate == "crash_rate"
    for env_id in (FROZENLAKE_ID, GAMBLING_ID, "PointMaze_UMaze-v3", "AntMaze_UMaze-v5"):
        assert task_of(env_id).rate == "success_rate"


def test_only_the_lake_has_an_optimum_and_map_facts():
    for env_id in D2T2_IDS:
        env = gym.make(env_id)
        task = task_of(env_id)
        facts = dict(task.facts(env))
        if env_id == FROZENLAKE_ID:
            assert 0 < task.optimum(env) <= 1 and facts["frozenlake_map"][0] == "SFFF"
        else:
            assert task.optimum(env) is None and facts == {}
        env.close()


def test_make_env_fn_refuses_unknown_ids_and_bad_kwargs_now():
    with pytest.raises(ConfigError, match="d2t2/Tailgate-v0"):
        make_env_fn("Nope-v0", {}, None)
    with pytest.raises(ConfigError, match="cannot make environment"):
        make_env_fn(TAILGATE_ID, {"no_such_kwarg": 1}, None)
    env = make_env_fn(FROZENLAKE_ID, {}, 7)()
    assert env.spec.max_episode_steps == 7
    env.close()


def test_maze_envs_leave_no_scratch_model_file_in_the_temp_folder(tmp_path, monkeypatch):
    # gymnasium-robotics writes one ant_maze<time>.xml per maze env and never deletes it
    if importlib.util.find_spec("gymnasium_robotics") is None:
        pytest.skip("needs gymnasium-robotics")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    kept = tmp_path / "mine.xml"
    kept.write_text("<mujoco/>")
    envs = [make_env("PointMaze_UMaze-v3"), make_env_fn("PointMaze_UMaze-v3", {}, 5)()]
    for env in envs:
        assert env.unwrapped.tmp_xml_file_path.startswith(str(tmp_path))  # it was written there
        env.reset(seed=0)
        env.step(env.action_space.sample())  # the model was read before the file went
        env.close()
    assert [p.name for p in tmp_path.iterdir()] == ["mine.xml"]


def _named_tasks(text: str) -> list[tuple[int, str]]:
    """(line, token) of every task name in ``text``'s code: comments (tokenize) and docstrings
    (bare string expressions, ast) skipped."""
    docstrings = [
        range(node.lineno, node.end_lineno + 1)
        for node in ast.walk(ast.parse(text))
        if isinstance(node, ast.Expr)
        and isinstance(node.value, ast.Constant)
        and isinstance(node.value.value, str)
    ]
    return [
        (tok.start[0], tok.string)
        for tok in tokenize.generate_tokens(io.StringIO(text).readline)
        if tok.type != tokenize.COMMENT
        and not (tok.type == tokenize.STRING and any(tok.start[0] in r for r in docstrings))
        and TASK_NAMES.search(tok.string)
    ]


@pytest.mark.parametrize("package", ["evaluation", "pipeline", "serving"])
def test_evaluation_pipeline_and_serving_name_no_task(package):
    files = [p for p in sorted((SRC / package).rglob("*.py"))]
    assert files
    hits = [
        f"{p.relative_to(SRC)}:{line}: {token[:60]}"
        for p in files
        for line, token in _named_tasks(p.read_text())
    ]
    assert hits == []


def test_the_name_check_sees_code_and_skips_comments_and_docstrings():
    code = (
        '"""Tailgate docs."""\n'
        "# FrozenLake\n"
        "def f():\n"
        '    """gambling"""\n'
        '    return "PointMaze" + f"{1} tailgate"\n'
    )
    # f-strings are one STRING token before Python 3.12, several tokens from 3.12 on
    hits = [token for _, token in _named_tasks(code)]
    assert len(hits) == 2 and hits[0] == '"PointMaze"' and "tailgate" in hits[1]


def test_a_window_or_a_huge_kwarg_is_one_short_line():
    with pytest.raises(ConfigError, match="render_mode 'human' opens windows"):
        make_env_fn(TAILGATE_ID, {"render_mode": "human"}, None)
    with pytest.raises(ConfigError) as err:
        make_env_fn(FROZENLAKE_ID, {"desc": ["SFFG" * 1000] * 1000}, None)
    assert len(str(err.value)) < 1000 and "\n" not in str(err.value)
