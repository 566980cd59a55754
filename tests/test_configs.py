"""The config registry: every shipped config loads against its schema; bad configs are clear."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from d2t2.cli import main
from d2t2.config import config_root, list_configs, load_experiment, load_named, parse_overrides
from d2t2.errors import ConfigError
from d2t2.methods import METHODS

TASKS = ("frozenlake", "tailgate", "pointmaze", "gambling")


@pytest.mark.parametrize("kind", ["env", "data", "stage", "experiment"])
def test_every_shipped_config_loads_against_its_schema(kind):
    names = list_configs(kind)[kind]
    assert names
    for name in names:
        cfg = load_named(kind, name)
        assert cfg is not None


def test_every_task_method_experiment_exists_and_picks_its_method():
    names = set(list_configs("experiment")["experiment"])
    for task in TASKS:
        for method in (m for m in METHODS.values() if not m.diagnostic):
            name = f"{task}-{method.name}"
            assert name in names
            cfg = load_experiment(name)
            assert cfg.method == method.name
            assert cfg.registered_model_name == name
            for stage in method.stages:
                assert stage in cfg.stages
        for method in (m for m in METHODS.values() if m.diagnostic):
            assert f"{task}-{method.name}" not in names
            cfg = load_experiment(f"{task}-d2t2", {"method": method.name})
            assert set(method.stages) <= set(cfg.stages)


@pytest.mark.parametrize("task", TASKS)
def test_every_task_has_the_papers_sizes_as_a_named_profile(task):
    """``size=paper`` is DT's shape over the task's small defaults (docs/benchmarks.md,
    "Choosing the defaults"); every method of the task loads with it."""
    default = load_experiment(f"{task}-d2t2")
    paper = load_experiment(f"{task}-d2t2", {"size": "paper"})
    assert (default.size, paper.size) == ("default", "paper")
    assert paper.data.batch_size == 64 < default.data.batch_size
    for stage in ("guidance", "policy"):
        assert paper.stages[stage].trainer.max_steps > default.stages[stage].trainer.max_steps
    if task != "gambling":  # gambling's transformers were 32 wide before too
        assert (
            paper.stages["policy"].params["n_embd"]
            == 64
            > default.stages["policy"].params["n_embd"]
        )
    for method in (m for m in METHODS.values() if not m.diagnostic):
        load_experiment(f"{task}-{method.name}", {"size": "paper"})


def test_a_size_profile_comes_before_the_command_line_and_an_unknown_one_is_named():
    cfg = load_experiment("frozenlake-d2t2", {"size": "paper", "stages.policy.params.n_layer": 5})
    assert cfg.stages["policy"].params["n_layer"] == 5  # the command line wins
    assert cfg.stages["policy"].params["n_embd"] == 64  # the profile
    with pytest.raises(
        ConfigError, match=r"size 'huge' is not defined here \(sizes: default, paper\)"
    ):
        load_experiment("frozenlake-d2t2", {"size": "huge"})


def test_a_size_profile_of_unknown_keys_is_refused(tmp_path, monkeypatch):
    root = _conf_copy(tmp_path, monkeypatch)
    (root / "experiment" / "sized.yaml").write_text(
        "extends: gambling\nsizes:\n  big:\n    stages.policy.trainer.max_stepz: 64\n"
        "  wide:\n    stages.policy.params.n_embdd: 64\n"
    )
    with pytest.raises(ConfigError, match="sized.yaml: sizes.big: .*max_stepz"):
        load_experiment("sized", {"size": "big"})
    with pytest.raises(ConfigError, match="sized.yaml.*n_embdd"):
        load_experiment("sized", {"size": "wide"})
    load_experiment("sized")  # profiles are only read when asked for


def test_env_follows_the_data_through_interpolation():
    cfg = load_experiment("frozenlake-d2t2", {"data.recipe_params.p": 0.8})
    assert cfg.env.kwargs["p"] == 0.8
    cfg = load_experiment("tailgate-dt", {"data.recipe_params.d_mark": 30.0})
    assert cfg.env.kwargs["d_mark"] == 30.0


def _load(name, *pairs):
    return load_experiment(name, parse_overrides(pairs))


def test_overrides_are_typed_and_checked():
    cfg = _load("tailgate-d2t2", "stages.policy.params.n_layer=5", "seed=3")
    assert cfg.stages["policy"].params["n_layer"] == 5 and cfg.seed == 3
    with pytest.raises(ConfigError, match="seed"):
        _load("tailgate-d2t2", "seed=abc")
    with pytest.raises(ConfigError, match="no such key"):
        _load("tailgate-d2t2", "stages.policy.trainer.max_stepz=3")
    with pytest.raises(ConfigError, match="params.n_layers"):
        _load("tailgate-d2t2", "stages.policy.params.n_layers=3")
    with pytest.raises(ConfigError, match="params.n_layer' should be int"):
        _load("tailgate-d2t2", "stages.policy.params.n_layer=deep")


def test_the_one_override_parser_types_values():
    assert parse_overrides(["a=4", "b=0.5", "c=true", "d=4x4", "e=[1, 2]", "f="]) == {
        "a": 4,
        "b": 0.5,
        "c": True,
        "d": "4x4",
        "e": [1, 2],
        "f": "",
    }
    with pytest.raises(ConfigError, match="not key=value"):
        parse_overrides(["seed"])


def test_the_old_gamma_key_is_refused_with_the_new_name(tmp_path, monkeypatch):
    with pytest.raises(ConfigError, match="steering_gamma"):
        _load("tailgate-d2t2", "gamma=0.9")
    root = _conf_copy(tmp_path, monkeypatch)
    (root / "experiment" / "old.yaml").write_text("extends: gambling\ngamma: 0.9\n")
    with pytest.raises(ConfigError, match="old.yaml.*steering_gamma"):
        load_experiment("old")
    assert _load("tailgate-d2t2", "steering_gamma=0.9").steering_gamma == 0.9


@pytest.mark.parametrize(
    "override",
    [
        "stages.policy.params.context_length=3",  # data.context_length owns the window
        "stages.guidance.params.context_length=3",
        "stages.policy.params.obs_dim=7",
        "stages.policy.params.conditioning=rtg",  # the method decides
        "stages.value.params.horizon=9",  # the evaluation env's time limit
    ],
)
def test_params_the_data_or_the_method_decide_are_refused(override):
    with pytest.raises(ConfigError, match="comes from the data or the method"):
        _load("tailgate-d2t2", override)


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("steering_gamma=2", "steering_gamma"),
        ("steering_gamma=0", "steering_gamma"),
        ("stages.value.params.gamma=1.5", "params.gamma"),
        ("stages.policy.params.lr=-1", "params.lr"),
        ("seed=-1", "seed"),
        ("data.seed=-2", "data.seed"),
        ("stages.policy.params.n_head=3", "params.n_head"),  # 64 is not a multiple of 3
        ("stages.policy.params.dropout=2", "params.dropout"),
        ("torch_threads=0", "torch_threads"),
        ("stages.policy.trainer.max_steps=-5", "max_steps"),
        ("stages.policy.trainer.max_steps=0", "max_steps"),
        ("stages.policy.trainer.ema_decay=1", "trainer.ema_decay"),
        ("stages.value.trainer.ema_decay=0", "trainer.ema_decay"),
        ("stages.policy.params.n_layer=0", "params.n_layer"),
        ("stages.guidance.params.n_layer=-1", "params.n_layer"),
        ("stages.latent.params.latent_dim=0", "params.latent_dim"),
        ("stages.value.params.expectile=1.5", "params.expectile"),
        ("data.context_length=0", "data.context_length"),
        ("data.val_fraction=1", "data.val_fraction"),
        ("evaluation.episodes=0", "evaluation.episodes"),
        ("registered_model_name=../evil", "registered_model_name"),
        ("seed=99999999999999999999", "seed"),  # beyond numpy's 32-bit seeds
        ("evaluation.seed=4294967296", "evaluation.seed"),
        # DDP would rerun the command in a child that waits on the parent's stage lock
        ("stages.policy.trainer.devices=2", "trainer.devices"),
    ],
)
def test_values_out_of_range_are_one_line_before_anything_runs(override, key):
    with pytest.raises(ConfigError) as err:
        _load("tailgate-d2t2", override)
    assert key in str(err.value) and "\n" not in str(err.value)


def test_config_names_cannot_be_paths(tmp_path):
    evil = tmp_path / "evil.yaml"
    evil.write_text("method: bc\n")
    for name in (str(tmp_path / "evil"), "../experiment/tailgate-d2t2", "a/b"):
        with pytest.raises(ConfigError, match="not a valid name"):
            load_experiment(name)


def test_resolvers_are_refused_in_files_and_overrides(tmp_path, monkeypatch):
    monkeypatch.setenv("SECRET", "hunter2")
    with pytest.raises(ConfigError, match="resolvers"):
        _load("tailgate-d2t2", "description=${oc.env:SECRET}")
    root = _conf_copy(tmp_path, monkeypatch)
    (root / "experiment" / "leak.yaml").write_text(
        "extends: gambling\ndescription: ${oc.env:SECRET}\n"
    )
    with pytest.raises(ConfigError, match="leak.yaml.*resolvers"):
        load_experiment("leak")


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


def test_typed_configs_cross_the_boundary():
    from d2t2.config.schema import ExperimentConfig, StageConfig, TrainerConfig

    cfg = load_experiment("gambling-d2t2")
    assert isinstance(cfg, ExperimentConfig)
    assert isinstance(cfg.stages["value"], StageConfig)
    assert isinstance(cfg.stages["value"].trainer, TrainerConfig)


def test_a_method_runs_only_with_the_stage_params_it_needs():
    from d2t2.errors import ConfigError

    cfg = load_experiment("gambling-d2t2-steer-n")
    assert cfg.stages["guidance"].params["head"] == "codebook"
    with pytest.raises(ConfigError, match=r"needs stages\.guidance\.params\.head=codebook"):
        load_experiment("gambling-d2t2", {"method": "d2t2-steer-n"})
    with pytest.raises(ConfigError, match=r"params\.head: must be one of regression, codebook"):
        load_experiment("gambling-d2t2-steer-n", {"stages.guidance.params.head": "foo"})
