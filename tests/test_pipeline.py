"""`d2t2 run`: every experiment runs end to end (smoke), stages are cached and resumed."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from d2t2.bundle import load_bundle
from d2t2.cli import main
from d2t2.methods import METHODS
from d2t2.pipeline import run_pipeline

CONFIGURED = [m for m in METHODS if not METHODS[m].diagnostic]
#: ablations run as `method=NAME` on a task's experiment, once each on the smallest task
DIAGNOSTIC = [m for m in METHODS if METHODS[m].diagnostic]
#: Every method on the smallest discrete task and on a continuous one; the other tasks (their
#: recipes, envs and task settings) with the paper's and our full stage sets. Every
#: ``TASK-METHOD`` config is loaded against its schema in tests/test_configs.py.
SMOKE_RUNS = (
    [(t, m) for t in ("gambling", "tailgate") for m in CONFIGURED]
    + [(t, m) for t in ("frozenlake", "pointmaze") for m in ("d2t2", "d2t2-steer")]
    + [("gambling", m) for m in DIAGNOSTIC]
)


@pytest.mark.parametrize(("task", "method"), SMOKE_RUNS)
def test_every_experiment_runs_in_smoke_mode(task, method, tmp_path):
    if task == "pointmaze":
        pytest.importorskip("gymnasium_robotics")
    if METHODS[method].diagnostic:
        result = run_pipeline(
            f"{task}-d2t2", {"method": method}, smoke=True, home=tmp_path, progress=False
        )
    else:
        result = run_pipeline(f"{task}-{method}", smoke=True, home=tmp_path, progress=False)
    assert list(result.stages) == list(METHODS[method].stages)
    assert all(not r.cached for r in result.stages.values())
    bundle = load_bundle(result.bundle_path)
    assert set(bundle.modules) == set(METHODS[method].bundle_modules)
    assert bundle.manifest["method"] == method
    assert bundle.manifest["dataset"]["digest"] == result.dataset_digest
    assert not any(p.suffix in (".pt", ".ckpt", ".pkl") for p in result.bundle_path.iterdir())


def test_rerun_reuses_stages_and_a_policy_change_retrains_only_the_policy(tmp_path):
    first = run_pipeline("gambling-d2t2-n", smoke=True, home=tmp_path, progress=False)
    again = run_pipeline("gambling-d2t2-n", smoke=True, home=tmp_path, progress=False)
    assert all(r.cached for r in again.stages.values())
    assert {n: r.key for n, r in again.stages.items()} == {
        n: r.key for n, r in first.stages.items()
    }
    changed = run_pipeline(
        "gambling-d2t2-n",
        ["stages.policy.params.n_layer=1"],
        smoke=True,
        home=tmp_path,
        progress=False,
    )
    assert changed.stages["value"].cached and changed.stages["guidance"].cached
    assert not changed.stages["policy"].cached
    # a new gamma changes the steering targets, so the guidance model retrains; the value stays
    regamma = run_pipeline(
        "gambling-d2t2-n", ["steering_gamma=0.7"], smoke=True, home=tmp_path, progress=False
    )
    assert regamma.stages["value"].cached
    # (the guidance stage's key does not see gamma: its labels do; see test below)


@pytest.mark.parametrize("setting", ["data.batch_size=4", "data.batches_per_epoch=3"])
def test_a_new_batch_setting_retrains_the_stages(tmp_path, setting):
    """What the batches are made of changes what a stage learns: not a cache hit."""
    first = run_pipeline("gambling-bc", smoke=True, home=tmp_path, progress=False)
    changed = run_pipeline("gambling-bc", [setting], smoke=True, home=tmp_path, progress=False)
    assert not changed.stages["policy"].cached
    assert changed.stages["policy"].key != first.stages["policy"].key


def test_a_stage_of_its_own_batch_size_trains_on_it_and_only_it_retrains(tmp_path):
    first = run_pipeline("gambling-d2t2-n", smoke=True, home=tmp_path, progress=False)
    own = run_pipeline(
        "gambling-d2t2-n", ["stages.value.batch_size=16"], smoke=True, home=tmp_path, progress=False
    )
    assert not own.stages["value"].cached
    assert own.stages["value"].key != first.stages["value"].key

    def fit_batch_size(stage):
        return yaml.safe_load((stage.directory / "fit.yaml").read_text())["data"]["batch_size"]

    assert fit_batch_size(own.stages["value"]) == 16
    # the stages after it keep data.batch_size (8 in smoke mode); they retrain on its labels
    assert fit_batch_size(own.stages["guidance"]) == fit_batch_size(first.stages["guidance"]) == 8
    # null is data.batch_size: the same stage as before
    default = run_pipeline(
        "gambling-d2t2-n",
        ["stages.value.batch_size=null"],
        smoke=True,
        home=tmp_path,
        progress=False,
    )
    assert (
        default.stages["value"].cached and default.stages["value"].key == first.stages["value"].key
    )


def test_guidance_stage_cache_follows_the_steering_targets(tmp_path):
    """Eq. 4's gamma decides which future state is the target: the value stage is shared, and
    the guidance stage is retrained exactly when its targets change."""
    budget = "stages.value.trainer.max_steps=300"
    a = run_pipeline(
        "frozenlake-d2t2-n",
        [budget, "steering_gamma=0.3"],
        smoke=True,
        home=tmp_path,
        progress=False,
    )
    b = run_pipeline(
        "frozenlake-d2t2-n",
        [budget, "steering_gamma=0.99"],
        smoke=True,
        home=tmp_path,
        progress=False,
    )
    assert a.stages["value"].key == b.stages["value"].key and b.stages["value"].cached

    def targets(result):
        with np.load(result.stages["guidance"].directory / "input_labels.npz") as z:
            return z["guidance_target"]

    same_targets = np.array_equal(targets(a), targets(b))
    assert not same_targets  # a trained V rises or falls along the episode: gamma matters
    assert a.stages["guidance"].key != b.stages["guidance"].key


def _weights(result) -> dict[str, str]:
    """sha256 of each stage's saved weights."""
    return {
        name: hashlib.sha256((r.directory / "model.safetensors").read_bytes()).hexdigest()
        for name, r in result.stages.items()
    }


@pytest.mark.parametrize(
    ("experiment", "stage", "crash_at", "extra"),
    [
        ("gambling-bc", "policy", 7, ()),  # mid-epoch (4 batches an epoch): resumes at step 6
        ("gambling-bc", "policy", 5, ()),  # resumes at step 4, an epoch's end
        # the checkpoint holds the average as the weights and the live ones beside it
        ("gambling-bc", "policy", 7, ("stages.policy.trainer.ema_decay=0.5",)),
        ("gambling-d2t2", "latent", 7, ()),  # the VAE draws from the global generator
        ("frozenlake-iql", "value", 7, ()),  # the time-aware critic draws the steps it reads
    ],
)
def test_an_interrupted_stage_resumes_to_an_uninterrupted_runs_weights(
    experiment, stage, crash_at, extra, tmp_path, monkeypatch
):
    from d2t2.stages import STAGES

    overrides = [f"stages.{stage}.trainer.max_steps=8", f"stages.{stage}.params.dropout=0.1"]
    if stage != "policy":
        overrides.pop()
    overrides += extra
    uninterrupted = run_pipeline(
        experiment, overrides, smoke=True, home=tmp_path / "whole", progress=False
    )

    stage_cls = type(uninterrupted.stages[stage].module)
    assert stage_cls in STAGES.values()
    original = stage_cls.training_step
    calls = {"n": 0}

    def failing(self, batch, batch_idx):
        calls["n"] += 1
        if calls["n"] == crash_at:
            raise RuntimeError("simulated crash")
        return original(self, batch, batch_idx)

    home = tmp_path / "interrupted"
    monkeypatch.setattr(stage_cls, "training_step", failing)
    with pytest.raises(RuntimeError, match="simulated crash"):
        run_pipeline(experiment, overrides, smoke=True, home=home, progress=False)
    stage_dirs = [p for p in (home / "stages" / stage).iterdir() if p.is_dir()]
    assert len(stage_dirs) == 1 and (stage_dirs[0] / "checkpoints" / "last.ckpt").is_file()
    assert not (stage_dirs[0] / "done.json").exists()

    monkeypatch.setattr(stage_cls, "training_step", original)
    starts = []
    monkeypatch.setattr(
        stage_cls, "on_train_start", lambda self: starts.append(self.trainer.global_step)
    )
    result = run_pipeline(experiment, overrides, smoke=True, home=home, progress=False)
    resumed_at = crash_at - 1  # checkpoints every 2 steps, the crash in step crash_at
    assert starts == [resumed_at]
    done = json.loads((result.stages[stage].directory / "done.json").read_text())
    assert done["steps"] == 8 and done["resumed_at_step"] == resumed_at
    assert done["resumed_exactly"] is True
    assert result.stages[stage].key == uninterrupted.stages[stage].key
    assert _weights(result) == _weights(uninterrupted)

    again = run_pipeline(experiment, overrides, smoke=True, home=home, progress=False)
    assert again.stages[stage].cached and again.stages[stage].resumed_at_step == resumed_at
    from mlflow.tracking import MlflowClient

    from d2t2 import tracking

    client = MlflowClient(tracking.tracking_uri())
    experiment_id = client.get_experiment_by_name(tracking.TRAINING_EXPERIMENT).experiment_id
    tagged = client.search_runs(
        [experiment_id],
        f"tags.`d2t2.stage.{stage}.resumed_at_step` = '{resumed_at}'",
        max_results=10,
    )
    assert len(tagged) == 2  # both pipeline runs that used the resumed stage say so


def test_a_stage_key_pins_its_weights_whatever_was_cached(tmp_path):
    """Issue 32, item 4: retrained after its folder is deleted, or trained after another
    method left the stages before it in the cache, a stage hashes equal to the first run."""
    import shutil

    experiment = "gambling-d2t2"  # value, guidance, latent, policy
    fresh = run_pipeline(experiment, smoke=True, home=tmp_path / "a", progress=False)
    weights = _weights(fresh)
    assert len(set(weights.values())) == 4

    for name in ("guidance", "latent", "policy"):
        shutil.rmtree(fresh.stages[name].directory)
    retrained = run_pipeline(experiment, smoke=True, home=tmp_path / "a", progress=False)
    assert [n for n, r in retrained.stages.items() if not r.cached] == [
        "guidance",
        "latent",
        "policy",
    ]
    assert _weights(retrained) == weights

    # another home where IQL trained the value stage first: the rest trains after a cached one
    other = tmp_path / "b"
    run_pipeline("gambling-iql", smoke=True, home=other, progress=False)
    after_iql = run_pipeline(experiment, smoke=True, home=other, progress=False)
    assert after_iql.stages["value"].cached
    assert {n: r.key for n, r in after_iql.stages.items()} == {
        n: r.key for n, r in fresh.stages.items()
    }
    assert _weights(after_iql) == weights


def test_ema_decay_ends_the_stage_with_the_average_of_its_steps_weights(tmp_path, monkeypatch):
    """``trainer.ema_decay`` d: the saved weights are w_1 after the first update and d * avg
    + (1 - d) * w_t after each next one, of the live weights w_t; ``fit.yaml`` names the
    callback, so `d2t2 fit` retrains the same average."""
    import torch
    from safetensors.torch import load_file

    from d2t2.stages import PolicyStage

    steps: list[dict[str, torch.Tensor]] = []
    monkeypatch.setattr(
        PolicyStage,
        "on_train_batch_end",
        lambda self, *a: steps.append({n: p.detach().clone() for n, p in self.named_parameters()}),
    )
    # an ASHA rung at step 3 evaluates the average of steps 1-3, then training goes on
    at_rung = []
    monkeypatch.setattr(
        "d2t2.pipeline.run.evaluate_live_stage",
        lambda run, modules, stage: (
            at_rung.append({n: p.detach().clone() for n, p in stage.named_parameters()}) or {}
        ),
    )
    overrides = ["stages.policy.trainer.max_steps=6", "stages.policy.trainer.ema_decay=0.5"]
    result = run_pipeline(
        "gambling-bc",
        overrides,
        smoke=True,
        home=tmp_path,
        progress=False,
        rungs=[3, 6],
        report=lambda step, metrics: None,
    )
    assert len(steps) == 6 and len(at_rung) == 1
    averages = [dict(steps[0])]
    for live in steps[1:]:
        averages.append({n: 0.5 * averages[-1][n] + 0.5 * live[n] for n in live})
    assert all(torch.allclose(at_rung[0][n], averages[2][n], atol=1e-6) for n in at_rung[0])
    average = averages[-1]
    saved = load_file(result.stages["policy"].directory / "model.safetensors")
    assert all(torch.allclose(saved[n], average[n], atol=1e-6) for n in average)
    assert not all(torch.equal(saved[n], steps[-1][n]) for n in average)

    plain = run_pipeline("gambling-bc", overrides[:1], smoke=True, home=tmp_path, progress=False)
    assert plain.stages["policy"].key != result.stages["policy"].key
    fit = yaml.safe_load((result.stages["policy"].directory / "fit.yaml").read_text())
    assert fit["trainer"]["callbacks"] == [
        {
            "class_path": "lightning.pytorch.callbacks.EMAWeightAveraging",
            "init_args": {"decay": 0.5, "use_buffers": False},
        }
    ]
    plain_fit = yaml.safe_load((plain.stages["policy"].directory / "fit.yaml").read_text())
    assert "callbacks" not in plain_fit["trainer"]
    monkeypatch.setenv("D2T2_HOME", str(tmp_path))
    policy = result.stages["policy"].directory
    assert main(["fit", "--config", str(policy / "fit.yaml")]) == 0
    (checkpoint,) = (policy / "fit").glob("*/*/checkpoints/*.ckpt")
    refit = torch.load(checkpoint, map_location="cpu", weights_only=True)["state_dict"]
    assert all(torch.equal(refit[k], saved[k]) for k in saved)


def test_value_stage_budget_counts_whole_updates(tmp_path):
    result = run_pipeline(
        "gambling-iql",
        ["stages.value.trainer.max_steps=5"],
        smoke=True,
        home=tmp_path,
        progress=False,
    )
    assert int(result.stages["value"].module.updates) == 5


def test_pipeline_labels_feed_the_next_stage(tmp_path):
    from d2t2.data import load_trajectories

    result = run_pipeline("frozenlake-d2t2", smoke=True, home=tmp_path, progress=False)
    store = load_trajectories(result.dataset_id)
    with np.load(result.stages["value"].directory / "labels.npz") as labels:
        assert labels["value"].shape == (store.num_steps,)
        assert labels["final_value"].shape == (store.num_episodes,)
    with np.load(result.stages["policy"].directory / "input_labels.npz") as inputs:
        assert {"value", "guidance_target", "guidance", "latent"} <= set(inputs.files)
        latent_dim = result.config.stages["latent"].params["latent_dim"]
        assert inputs["latent"].shape == (store.num_steps, latent_dim)
        assert inputs["guidance_target"].shape == (store.num_steps, store.obs_dim)


def test_run_cli_and_fit_cli_retrain_a_stage(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("D2T2_HOME", str(tmp_path / "home"))
    assert main(["run", "gambling-vdt", "--smoke", "--no-progress", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(summary["stages"]) == {"value", "policy"}
    policy = Path(summary["stages"]["policy"]["directory"])
    assert main(["fit", "--config", str(policy / "fit.yaml")]) == 0
    # the stage's own seed and Trainer settings: the same weights, on the same thread count
    # (`d2t2 run` trains on `torch_threads`, 1, which the run left this process at)
    import torch
    from safetensors.torch import load_file

    (checkpoint,) = (policy / "fit").glob("*/*/checkpoints/*.ckpt")
    refit = torch.load(checkpoint, map_location="cpu", weights_only=True)["state_dict"]
    trained = load_file(policy / "model.safetensors")
    assert refit.keys() == trained.keys()
    assert all(torch.equal(refit[k], trained[k]) for k in trained)
    import mlflow

    client = mlflow.MlflowClient()
    fit_runs = client.search_runs([client.get_experiment_by_name("d2t2-fit").experiment_id])
    assert len(fit_runs) == 1 and "train/loss" in fit_runs[0].data.metrics
    artifacts = [a.path for a in client.list_artifacts(fit_runs[0].info.run_id, "config")]
    assert artifacts == ["config/fit.yaml"]
    assert main(["run", "no-such-experiment"]) == 2
    assert "no-such-experiment" in capsys.readouterr().err


def test_fit_refuses_a_model_outside_the_registry(tmp_path, capsys):
    config = tmp_path / "evil.yaml"
    config.write_text("model:\n  class_path: os.system\n")
    assert main(["fit", "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert "os.system" in err and "not a d2t2 stage" in err


def test_an_env_other_than_the_datas_is_refused_before_training(tmp_path, capsys, monkeypatch):
    import importlib.util

    # not importorskip: importing gymnasium-robotics prints a notice into the captured stderr
    if importlib.util.find_spec("gymnasium_robotics") is None:
        pytest.skip("needs gymnasium-robotics")
    monkeypatch.setenv("D2T2_HOME", str(tmp_path))
    code = main(["run", "pointmaze-bc", "--smoke", "data.recipe_params.maze=medium"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "set env.id=PointMaze_Medium-v3" in err and "\n" not in err
    assert not (tmp_path / "stages").exists()


def test_smoke_also_shrinks_what_the_recipe_says_and_an_override_still_wins():
    """Tailgate's Monte Carlo references (14 drivers x 300 episodes) cost a smoke run more than
    its training: ``--smoke`` takes the recipe's ``smoke_params`` too."""
    from d2t2.collect import get_recipe
    from d2t2.pipeline import resolve_config, smoke_overrides

    assert get_recipe("tailgate").smoke_params == {"ref_episodes": 10}
    assert smoke_overrides("tailgate-d2t2")["data.recipe_params.ref_episodes"] == 10
    assert resolve_config("tailgate-d2t2", smoke=True).data.recipe_params["ref_episodes"] == 10
    mine = resolve_config("tailgate-d2t2", ["data.recipe_params.ref_episodes=5"], smoke=True)
    assert mine.data.recipe_params["ref_episodes"] == 5
    assert "ref_episodes" not in resolve_config("tailgate-d2t2").data.recipe_params
    assert not any("recipe_params" in k for k in smoke_overrides("gambling-d2t2"))


def test_a_new_actor_setting_retrains_nothing_and_is_what_the_bundle_evaluates(tmp_path, capsys):
    first = run_pipeline("gambling-d2t2-steer-n", smoke=True, home=tmp_path, progress=False)
    changed = run_pipeline(
        "gambling-d2t2-steer-n",
        ["actor.q_margin=0.5", "actor.select=argmax"],
        smoke=True,
        home=tmp_path,
        progress=False,
    )
    assert all(r.cached for r in changed.stages.values())
    assert {n: r.key for n, r in changed.stages.items()} == {
        n: r.key for n, r in first.stages.items()
    }
    assert changed.bundle_path != first.bundle_path  # the first bundle is not overwritten
    assert load_bundle(first.bundle_path).actor.select == "q"
    assert load_bundle(changed.bundle_path).manifest["actor"]["q_margin"] == 0.5
    assert changed.evaluation.config["actor"]["select"] == "argmax"
    assert first.evaluation.config["actor"]["select"] == "q"

    # `d2t2 evaluate --actor` over the recorded settings; a wrong name is one line, exit 2
    argv = ["evaluate", str(first.bundle_path), "--episodes", "2", "--no-plots", "--no-progress"]
    assert main([*argv, "--actor", "q_margin=0.25", "--json", "--out", str(tmp_path / "e")]) == 0
    evaluated = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert evaluated["config"]["actor"]["q_margin"] == 0.25
    assert main([*argv, "--actor", "margin=1"]) == 2
    assert "actor.margin: not an actor setting" in capsys.readouterr().err

    # a bundle from before the actor: section, its settings among g_zeta's params, still loads
    manifest_path = first.bundle_path / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    del manifest["actor"]
    manifest["modules"]["guidance"]["hparams"].update(select="q", min_prob=0.3)
    manifest_path.write_text(json.dumps(manifest))
    older = load_bundle(first.bundle_path)
    assert (older.actor.min_prob, older.actor.action_min_prob) == (0.3, 1.0)
