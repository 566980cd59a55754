"""The config registry: every shipped config loads against its schema; bad configs are clear."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from d2t2.cli import main
from d2t2.config import (
    METHOD_CONDITIONING,
    METHODS,
    config_root,
    list_configs,
    load_experiment,
    load_named,
)
from d2t2.errors import ConfigError

TASKS = ("frozenlake", "tailgate", "pointmaze", "gambling")


@pytest.mark.parametrize("kind", ["env", "data", "stage", "experiment"])
def test_every_shipped_config_loads_against_its_schema(kind):
    names = list_configs(kind)[kind]
    assert names
    for name in names:
        cfg = load_named(kind, name)
        assert cfg is not None


def test_the_24_task_method_experiments_exist_and_pick_their_method():
    names = set(list_configs("experiment")["experiment"])
    for task in TASKS:
        for method in METHODS:
            name = f"{task}-{method}"
            assert name in names
            cfg = load_experiment(name)
            assert cfg.method == method
            assert cfg.registered_model_name == name
            for stage in METHODS[method]:
                assert stage in cfg.stages


def test_env_follows_the_data_through_interpolation():
    cfg = load_experiment("frozenlake-d2t2", ["data.recipe_params.p=0.8"])
    assert cfg.env.kwargs.p == 0.8
    cfg = load_experiment("tailgate-dt", {"data.recipe_params.d_mark": 30.0})
    assert cfg.env.kwargs.d_mark == 30.0


def test_overrides_are_typed_and_checked():
    cfg = load_experiment("tailgate-d2t2", ["stages.policy.params.n_layer=5", "seed=3"])
    assert cfg.stages.policy.params.n_layer == 5 and cfg.seed == 3
    with pytest.raises(ConfigError, match="seed"):
        load_experiment("tailgate-d2t2", ["seed=abc"])
    with pytest.raises(ConfigError, match="no such key"):
        load_experiment("tailgate-d2t2", ["stages.policy.trainer.max_stepz=3"])
    with pytest.raises(ConfigError, match="params.n_layers"):
        load_experiment("tailgate-d2t2", ["stages.policy.params.n_layers=3"])
    with pytest.raises(ConfigError, match="params.n_layer' should be int"):
        load_experiment("tailgate-d2t2", ["stages.policy.params.n_layer=deep"])


def _conf_copy(tmp_path, monkeypatch) -> Path:
    import shutil

    root = tmp_path / "conf"
    shutil.copytree(config_root(), root)
    monkeypatch.setenv("D2T2_CONF", str(root))
    return root


def test_unknown_key_in_a_file_names_the_key_and_the_file(tmp_path, monkeypatch):
    root = _conf_copy(tmp_path, monkeypatch)
    (root / "experiment" / "typo.yaml").write_text("extends: gambling\nmethdo: dt\n")
    with pytest.raises(ConfigError) as err:
        load_experiment("typo")
    assert "methdo" in str(err.value) and "typo.yaml" in str(err.value)


def test_wrong_type_and_missing_value_and_bad_method(tmp_path, monkeypatch):
    root = _conf_copy(tmp_path, monkeypatch)
    (root / "experiment" / "badtype.yaml").write_text("extends: gambling\nseed: [1, 2]\n")
    with pytest.raises(ConfigError, match="badtype.yaml"):
        load_experiment("badtype")
    (root / "env" / "noid.yaml").write_text("kwargs: {}\n")
    (root / "experiment" / "noenv.yaml").write_text("extends: gambling\nenv: noid\n")
    with pytest.raises(ConfigError, match="id"):
        load_experiment("noenv")
    (root / "experiment" / "badmethod.yaml").write_text("extends: gambling\nmethod: ppo\n")
    with pytest.raises(ConfigError, match="ppo"):
        load_experiment("badmethod")
    (root / "experiment" / "badstage.yaml").write_text(
        "extends: gambling\nstages:\n  critic: {config: value}\n"
    )
    with pytest.raises(ConfigError, match="critic"):
        load_experiment("badstage")


def test_a_stage_kind_outside_the_registry_is_refused(tmp_path, monkeypatch):
    root = _conf_copy(tmp_path, monkeypatch)
    (root / "stage" / "evil.yaml").write_text("kind: os.system\nparams: {}\n")
    (root / "experiment" / "evil.yaml").write_text(
        "extends: gambling\nmethod: bc\nstages:\n  policy: {config: evil}\n"
    )
    with pytest.raises(ConfigError, match="os.system"):
        load_experiment("evil")


def test_configs_cli_lists_and_shows(capsys):
    assert main(["configs", "list", "experiment", "--json"]) == 0
    listing = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert "tailgate-d2t2" in listing["experiment"]
    assert main(["configs", "show", "tailgate-d2t2"]) == 0
    assert "extends: tailgate" in capsys.readouterr().out
    assert main(["configs", "show", "tailgate-d2t2", "--resolved"]) == 0
    assert "d2t2/Tailgate-v0" in capsys.readouterr().out
    assert main(["configs", "show", "nope"]) == 2
    assert "nope" in capsys.readouterr().err


def test_every_method_has_a_policy_conditioning_or_is_iql():
    for method, stages in METHODS.items():
        assert ("policy" in stages) == (method in METHOD_CONDITIONING)
