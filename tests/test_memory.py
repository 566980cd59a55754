"""The memory budget (d2t2.memory): sizes are refused in one line before memory is spent."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest

from d2t2.cli import main
from d2t2.errors import ConfigError
from d2t2.memory import LIMIT_VARIABLE, memory_limit, over_budget
from d2t2.stages import GuidanceStage, PolicyStage, ValueStage


def test_the_limit_is_a_share_of_the_machine_or_the_setting(monkeypatch):
    monkeypatch.delenv(LIMIT_VARIABLE, raising=False)
    assert memory_limit() > 2**28
    monkeypatch.setenv(LIMIT_VARIABLE, "2")
    assert memory_limit() == 2 * 2**30
    assert over_budget({"a": 2**30, "b": 2**30}) is None
    problem = over_budget({"small": 1.0, "weights": 3 * 2**30})
    assert "weights" in problem and LIMIT_VARIABLE in problem
    monkeypatch.setenv(LIMIT_VARIABLE, "lots")
    with pytest.raises(ConfigError, match=LIMIT_VARIABLE):
        memory_limit()


def test_estimates_grow_with_the_sizes_that_cost_memory():
    small = {"obs_dim": 16, "context_length": 20, "max_timestep": 100}
    policy = PolicyStage.memory_estimate({**small, "action_dim": 4, "discrete_actions": True}, 128)
    longer = PolicyStage.memory_estimate(
        {**small, "context_length": 200, "action_dim": 4, "discrete_actions": True}, 128
    )
    assert sum(policy.values()) < 2**30  # the defaults' size is far below any machine's limit
    assert longer["attention scores and mask"] == pytest.approx(
        100 * policy["attention scores and mask"]
    )
    guidance = GuidanceStage.memory_estimate({**small, "n_embd": 10**6}, 128)
    assert guidance["parameters, gradients and Adam state"] > 10**12
    value = ValueStage.memory_estimate(
        {"obs_dim": 16, "action_dim": 4, "discrete_actions": True}, 10**9
    )
    assert value["activations"] > 10**12


@pytest.mark.parametrize(
    "override",
    [
        "data.context_length=100000",
        "data.batch_size=1000000000",
        "stages.policy.params.n_layer=100000",
    ],
)
def test_a_run_too_big_for_the_machine_is_one_line_before_training(
    override, tmp_path, capsys, monkeypatch
):
    monkeypatch.setenv("D2T2_HOME", str(tmp_path))
    assert main(["run", "gambling-bc", "--smoke", override]) == 2
    err = capsys.readouterr().err.strip()
    assert "beyond the limit" in err and LIMIT_VARIABLE in err and "\n" not in err
    assert not (tmp_path / "stages" / "policy").exists()  # nothing trained, nothing cached


def test_an_npz_whose_headers_declare_too_much_is_refused_before_decompressing(
    tmp_path, capsys, monkeypatch
):
    # a 100 MB observations header over a few bytes of data: refused from the header alone
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f4", "fortran_order": False, "shape": (25_000_000, 1)}
    )
    path = tmp_path / "declares.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("observations.npy", header.getvalue() + b"\0" * 1000)
        for name, array in {
            "actions": np.zeros(3, np.int64),
            "rewards": np.zeros(3, np.float32),
            "terminations": np.array([0, 0, 1], bool),
        }.items():
            data = io.BytesIO()
            np.save(data, array)
            archive.writestr(f"{name}.npy", data.getvalue())
    monkeypatch.setenv(LIMIT_VARIABLE, "0.01")  # 10 MiB
    assert main(["data", "info", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "field 'observations'" in err and "beyond the limit" in err and "\n" not in err


def test_a_minari_file_whose_headers_declare_too_much_is_refused_before_reading(capsys):
    import os
    from pathlib import Path

    import h5py

    from tests.factories import make_minari_dataset

    make_minari_dataset("test/declares-v0", [3, 3])
    data = Path(os.environ["MINARI_DATASETS_PATH"]) / "test/declares-v0/data/main_data.hdf5"
    with h5py.File(data, "r+") as f:  # 40 GiB declared, nothing written: chunks stay unallocated
        f["episode_0"].create_dataset("huge", shape=(10**10, 1), dtype="f4", chunks=(1024, 1))
    assert data.stat().st_size < 10**7
    assert main(["data", "info", "test/declares-v0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "beyond the limit" in err and "episode_0/huge" in err and "\n" not in err


def test_a_late_stage_too_big_is_refused_before_the_first_trains(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("D2T2_HOME", str(tmp_path))
    # the policy comes after IQL, g_zeta and the VAE (whose latent_dim it reads)
    assert main(["run", "gambling-d2t2", "--smoke", "stages.policy.params.n_embd=1000000"]) == 2
    err = capsys.readouterr().err.strip()
    assert "stage policy" in err and "beyond the limit" in err
    assert not (tmp_path / "stages").exists()
