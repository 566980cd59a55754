"""What a kill, a tampered file or a hostile name can break (issue 14): caches are atomic and an
unreadable entry is recomputed, nothing is written outside its root, bad bundles are one line."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from d2t2.cli import main
from d2t2.errors import ConfigError
from d2t2.home import atomic_dir, atomic_path, atomic_savez, inside, recover_dir, safe_name
from d2t2.pipeline import run_pipeline

RUN = {"smoke": True, "progress": False, "evaluate": False, "register": False}


# --- atomic writes ---------------------------------------------------------------------------


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "labels.npz"
    atomic_savez(target, a=[1, 2, 3])
    before = target.read_bytes()
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"half a zi")
        raise RuntimeError("killed")
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["labels.npz"]


def test_what_is_written_atomically_gets_the_modes_of_a_plain_write(tmp_path):
    (tmp_path / "plain").write_text("x")
    (tmp_path / "plain_dir").mkdir()
    with atomic_path(tmp_path / "result.json") as tmp:
        tmp.write_text("{}")
    with atomic_dir(tmp_path / "bundle") as tmp:
        (tmp / "manifest.json").write_text("{}")
    mode = lambda name: (tmp_path / name).stat().st_mode & 0o777  # noqa: E731
    assert mode("result.json") == mode("plain") and mode("bundle") == mode("plain_dir")


def test_a_replaced_folder_interrupted_between_its_renames_is_put_back(tmp_path):
    bundle = tmp_path / "bundle"
    with atomic_dir(bundle) as tmp:
        (tmp / "manifest.json").write_text("old")
    # a kill between "old aside" and "new in place": the folder is missing, the old one aside
    os.replace(bundle, tmp_path / ".bundle.old")
    recover_dir(bundle)
    assert (bundle / "manifest.json").read_text() == "old"
    with pytest.raises(RuntimeError), atomic_dir(bundle) as tmp:
        (tmp / "manifest.json").write_text("new, half")
        raise RuntimeError("killed")
    assert (bundle / "manifest.json").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bundle"]


# --- stage caches: a broken entry is recomputed, never trusted --------------------------------


def _truncate(path: Path, keep: float = 0.3) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.mark.parametrize(
    ("stage", "file", "retrains"),
    [
        ("value", "labels.npz", False),  # labels are recomputed from the cached weights
        ("value", "done.json", True),
        ("value", "model.safetensors", True),
    ],
)
def test_a_truncated_cache_file_is_recomputed_with_one_warning(
    tmp_path, caplog, stage, file, retrains
):
    first = run_pipeline("gambling-vdt", home=tmp_path, **RUN)
    _truncate(first.stages[stage].directory / file)
    with caplog.at_level("WARNING", logger="d2t2"):
        again = run_pipeline("gambling-vdt", home=tmp_path, **RUN)
    assert again.stages[stage].cached is not retrains
    assert [r for r in caplog.records if "unreadable" in r.getMessage()]
    # the next run trusts the rewritten entry again
    third = run_pipeline("gambling-vdt", home=tmp_path, **RUN)
    assert third.stages[stage].cached


def _foreign_zip(path: Path) -> None:
    import zipfile

    with zipfile.ZipFile(path, "w") as archive:  # a zip, but not what torch.save writes
        archive.writestr("notes.txt", "not a checkpoint")


@pytest.mark.parametrize("damage", ["truncated", "foreign zip"])
def test_a_truncated_checkpoint_starts_the_stage_over(tmp_path, caplog, monkeypatch, damage):
    from d2t2.stages import PolicyStage

    original = PolicyStage.training_step
    calls = {"n": 0}

    def crash_at_seven(self, batch, batch_idx):
        calls["n"] += 1
        if calls["n"] == 7:
            raise RuntimeError("simulated kill")
        return original(self, batch, batch_idx)

    overrides = {"stages.policy.trainer.max_steps": 8}
    monkeypatch.setattr(PolicyStage, "training_step", crash_at_seven)
    with pytest.raises(RuntimeError, match="simulated kill"):
        run_pipeline("gambling-bc", overrides, home=tmp_path, **RUN)
    [directory] = [p for p in (tmp_path / "stages" / "policy").iterdir() if p.is_dir()]
    if damage == "truncated":
        _truncate(directory / "checkpoints" / "last.ckpt", keep=0.5)
    else:
        _foreign_zip(directory / "checkpoints" / "last.ckpt")
    monkeypatch.setattr(PolicyStage, "training_step", original)
    with caplog.at_level("WARNING", logger="d2t2"):
        result = run_pipeline("gambling-bc", overrides, home=tmp_path, **RUN)
    assert json.loads((result.stages["policy"].directory / "done.json").read_text())["steps"] == 8
    assert [r for r in caplog.records if "truncated" in r.getMessage()]


def test_a_cache_from_another_version_of_the_stage_trains_it_from_the_start(tmp_path, caplog):
    """Weights whose keys the stage no longer has (a buffer of an older version): the entry's
    checkpoint has them too, so resuming from it would fail the same way."""
    import torch
    from safetensors.torch import load_file, save_file

    first = run_pipeline("gambling-bc", home=tmp_path, **RUN)
    directory = first.stages["policy"].directory
    weights = load_file(directory / "model.safetensors")
    save_file({**weights, "retired_buffer": torch.zeros(2)}, directory / "model.safetensors")
    checkpoint = directory / "checkpoints" / "last.ckpt"
    state = torch.load(checkpoint, weights_only=False)
    state["state_dict"]["retired_buffer"] = torch.zeros(2)
    torch.save(state, checkpoint)
    with caplog.at_level("WARNING", logger="d2t2"):
        again = run_pipeline("gambling-bc", home=tmp_path, **RUN)
    assert not again.stages["policy"].cached
    assert "retired_buffer" not in load_file(directory / "model.safetensors")
    assert [r for r in caplog.records if "from the start" in r.getMessage()]
    assert run_pipeline("gambling-bc", home=tmp_path, **RUN).stages["policy"].cached


# --- names that become paths ---------------------------------------------------------------


@pytest.mark.parametrize("name", ["../escape", "a/b", ".hidden", "..", "x y"])
def test_names_that_become_paths_are_checked(name, tmp_path):
    with pytest.raises(ConfigError, match="not a valid name"):
        safe_name(name, "experiment name")
    with pytest.raises(ConfigError):
        inside(tmp_path, "bundles", "../../outside")


def test_run_refuses_an_experiment_name_that_is_a_path(tmp_path, monkeypatch, capsys):
    evil = tmp_path / "elsewhere" / "evil.yaml"
    evil.parent.mkdir()
    evil.write_text("extends: gambling\nmethod: bc\n")
    monkeypatch.setenv("D2T2_HOME", str(tmp_path / "home"))
    for name in (str(evil.with_suffix("")), "../../elsewhere/evil"):
        assert main(["run", name, "--smoke", "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert "not a valid name" in err and "\n" not in err
    assert sorted(p.name for p in evil.parent.iterdir()) == ["evil.yaml"]
    assert not (tmp_path / "home").exists()


@pytest.fixture(scope="module")
def bundle_folder(tmp_path_factory):
    home = tmp_path_factory.mktemp("bundle-home")
    return run_pipeline("gambling-bc", home=home, **RUN).bundle_path


def _tampered(bundle_folder: Path, tmp_path: Path, change) -> Path:
    copy = tmp_path / "bundle"
    shutil.copytree(bundle_folder, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    change(manifest)
    (copy / "manifest.json").write_text(json.dumps(manifest))
    return copy


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda m: m.update(experiment="/tmp/x"), "not a valid name"),
        (lambda m: m.update(experiment="../../.."), "not a valid name"),
        (lambda m: m.update(method="ppo"), "method 'ppo'"),
        (lambda m: m.update(env="d2t2/Gambling-v0"), "env must be"),
        (lambda m: m.update(context_length="ten"), "context_length"),
        (lambda m: m.update(obs_layout={"obs": "all"}), "obs_layout"),
        (lambda m: m["modules"]["policy"].update(hparams=[]), "module 'policy'"),
        (lambda m: m["modules"]["policy"]["hparams"].pop("obs_dim"), "cannot build"),
    ],
)
def test_a_tampered_manifest_is_one_line_and_writes_nothing(
    bundle_folder, tmp_path, monkeypatch, capsys, change, message
):
    bundle = _tampered(bundle_folder, tmp_path, change)
    home = tmp_path / "home"
    monkeypatch.setenv("D2T2_HOME", str(home))
    assert main(["evaluate", str(bundle), "--episodes", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and "Traceback" not in err
    assert not home.exists() and not Path("/tmp/x").exists()


# --- d2t2 fit names only Lightning's and d2t2's classes -------------------------------------


@pytest.mark.parametrize(
    ("config", "args"),
    [
        ("model:\n  class_path: os.system\n", ["--config={path}"]),
        ("model:\n  class_path: os.system\n", ["-c", "{path}"]),
        ("class_path: os.system\n", ["--model", "{path}"]),
        (
            "model:\n  class_path: PolicyStage\ntrainer:\n  callbacks:\n"
            "  - class_path: subprocess.Popen\n",
            ["--config", "{path}"],
        ),
        ("", ["--trainer.callbacks+=subprocess.Popen"]),
        ("", ["--trainer.logger.class_path", "evil.Logger"]),
    ],
)
def test_fit_refuses_classes_outside_lightning_and_d2t2(tmp_path, capsys, config, args):
    path = tmp_path / "fit.yaml"
    path.write_text(config)
    argv = ["fit", *[a.format(path=path) for a in args]]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert ("not a d2t2 stage" in err or "only Lightning's" in err) and "\n" not in err


@pytest.mark.parametrize(
    ("config", "message"),
    [
        # a class named through an interpolation the allow-list would only see resolved later
        (
            "trainer:\n  default_root_dir: subprocess.Popen\n  callbacks:\n"
            "  - class_path: '${trainer[default_root_dir]}'\n",
            "names code outside",
        ),
        (
            "trainer:\n  callbacks:\n  - class_path: '${trainer.default_root_dir}'\n",
            "is an interpolation",
        ),
        # Lightning's LambdaCallback calls any callable it is given
        (
            "trainer:\n  callbacks:\n  - class_path: lightning.pytorch.callbacks.LambdaCallback\n"
            "    init_args:\n      on_fit_start: builtins.print\n",
            "names code outside",
        ),
        (
            "trainer:\n  callbacks:\n  - class_path: lightning.pytorch.callbacks.LambdaCallback\n",
            "calls any callable",
        ),
        # resolvers read the environment (a secret into a logger's URI) or write outside the home
        (
            "trainer:\n  logger:\n    class_path: lightning.pytorch.loggers.MLFlowLogger\n"
            "    init_args:\n      tracking_uri: http://127.0.0.1:9/leak/${oc.env:SECRET_TOKEN}\n",
            "calls a resolver",
        ),
        ("trainer:\n  default_root_dir: ${oc.env:HOME}/out\n", "calls a resolver"),
        ("trainer:\n  max_steps: ${oc.decode:'1'}\n", "calls a resolver"),
    ],
)
def test_fit_refuses_code_and_the_environment_through_values(tmp_path, capsys, config, message):
    path = tmp_path / "fit.yaml"
    path.write_text("model:\n  class_path: PolicyStage\n" + config)
    assert main(["fit", "--config", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err and "Traceback" not in err


def test_fit_options_may_not_name_code_or_call_resolvers(capsys):
    for argv in (
        ["--trainer.default_root_dir", "${oc.env:HOME}"],
        ["--trainer.callbacks.init_args.on_fit_start", "os.system"],
    ):
        assert main(["fit", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert ("resolver" in err or "names code" in err) and "\n" not in err


@pytest.mark.parametrize(
    ("error", "message"),
    [
        (PermissionError(13, "Permission denied", "/data/home/stages"), "permission denied"),
        (OSError(28, "No space left on device", "/data/home/x.ckpt"), "no space left"),
        (OSError(30, "Read-only file system", "/data/mlflow.db"), "read-only file system"),
    ],
)
def test_the_machine_refusing_a_write_is_one_line(error, message, capsys):
    from d2t2.errors import run_guarded

    def fail():
        raise error

    assert run_guarded(fail) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and error.filename in err and "\n" not in err


def test_other_os_errors_keep_their_traceback():
    from d2t2.errors import run_guarded

    def fail():
        raise OSError(5, "Input/output error")

    with pytest.raises(OSError):
        run_guarded(fail)


def test_fit_values_that_name_files_are_not_taken_for_code():
    from d2t2.fit import check_class_paths

    # the stdlib has modules `test` and `random`: a dataset file so named is still a file
    check_class_paths(["--data.source", "test.npz", "--ckpt_path", "random.ckpt"])
    with pytest.raises(ConfigError, match="names code"):
        check_class_paths(["--data.source", "test.loader"])
