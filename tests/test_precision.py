"""bf16 mixed precision (issue 15): resolved per machine, only for the transformer stages, the
same loss as fp32 within a stated tolerance, and bundles that evaluate the same anywhere."""

from __future__ import annotations

import pytest
import torch

import d2t2.hardware as hardware
from d2t2.bundle import load_bundle
from d2t2.errors import ConfigError
from d2t2.evaluation import evaluate_bundle
from d2t2.pipeline import run_pipeline
from d2t2.pipeline.run import resolve_config

#: gambling BC, small enough for a CPU without native bf16 (where bf16 is emulated, slowly)
BUDGET = {
    "data.episodes": 300,
    "stages.policy.trainer.max_steps": 150,
    "stages.policy.params.n_embd": 32,
    "stages.policy.params.n_layer": 1,
    "stages.policy.params.n_head": 2,
    "stages.policy.params.dropout": 0.0,
    "stages.policy.params.lr": 0.003,
    "stages.policy.params.warmup_steps": 10,
    "stages.value.trainer.max_steps": 50,
}
#: |train loss bf16 - train loss fp32| over the last epoch, the same steps from one seed:
#: bf16 rounds activations to 8 bits of mantissa, so the two runs drift apart a little
LOSS_TOLERANCE = 0.01  # measured here: 0.68994 vs 0.68996


@pytest.mark.parametrize("native", [True, False])
def test_auto_resolves_by_the_hardware_and_only_transformers_take_bf16(monkeypatch, native):
    monkeypatch.setattr(hardware, "native_bf16", lambda accelerator="auto": native)
    wide = {"stages.policy.params.n_embd": hardware.CPU_BF16_MIN_WIDTH}
    cfg = resolve_config("gambling-vdt", wide)
    assert cfg.precision == ("bf16" if native else "fp32")
    expected = "bf16-mixed" if native else "32-true"
    assert cfg.stages["policy"].trainer.precision == expected
    assert cfg.stages["value"].trainer.precision == "32-true"  # IQL's targets stay fp32
    forced = resolve_config("gambling-vdt", {"precision": "fp32"})
    assert forced.precision == "fp32" and forced.stages["policy"].trainer.precision == "32-true"
    kept = resolve_config("gambling-vdt", {"stages.value.trainer.precision": "bf16-mixed"})
    assert kept.stages["value"].trainer.precision == "bf16-mixed"  # set explicitly: kept


def test_auto_trains_a_narrow_transformer_in_fp32_on_a_cpu_and_bf16_can_still_be_forced(
    monkeypatch,
):
    monkeypatch.setattr(hardware, "native_bf16", lambda accelerator="auto": True)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    narrow = {"stages.policy.params.n_embd": hardware.CPU_BF16_MIN_WIDTH // 2}
    assert resolve_config("gambling-bc", narrow).stages["policy"].trainer.precision == "32-true"
    forced = resolve_config("gambling-bc", {**narrow, "precision": "bf16"})
    assert forced.stages["policy"].trainer.precision == "bf16-mixed"


def test_an_unknown_precision_is_refused():
    with pytest.raises(ConfigError, match="precision"):
        resolve_config("gambling-bc", {"precision": "fp8"})


def _train_loss(result) -> float:
    """The policy's training loss, averaged over its last epoch as Lightning logged it."""
    return float(result.stages["policy"].metrics["train/loss"])


def test_a_stage_trained_in_bf16_reaches_the_fp32_loss_and_its_bundle_evaluates_the_same(
    tmp_path, monkeypatch
):
    runs = {}
    for precision in ("fp32", "bf16"):
        runs[precision] = run_pipeline(
            "gambling-bc",
            {**BUDGET, "precision": precision},
            home=tmp_path,
            progress=False,
            evaluate=False,
            register=False,
        )
    bf16 = runs["bf16"]
    assert bf16.config.stages["policy"].trainer.precision == "bf16-mixed"
    assert runs["fp32"].stages["policy"].key != bf16.stages["policy"].key  # not one cache entry
    fp32_loss, bf16_loss = _train_loss(runs["fp32"]), _train_loss(bf16)
    assert abs(bf16_loss - fp32_loss) <= LOSS_TOLERANCE, (fp32_loss, bf16_loss)

    bundle = load_bundle(bf16.bundle_path)
    assert bundle.manifest["precision"]["policy"] == "bf16-mixed"
    assert all(p.dtype == torch.float32 for p in bundle.modules["policy"].parameters())
    kw = {"episodes": 10, "num_envs": 5, "seed": 3, "progress": False}
    here = evaluate_bundle(bf16.bundle_path, **kw)
    monkeypatch.setattr(hardware, "native_bf16", lambda accelerator="auto": False)
    elsewhere = evaluate_bundle(bf16.bundle_path, **kw)
    assert here.episodes == elsewhere.episodes and here.metrics == elsewhere.metrics


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
def test_an_accelerator_the_machine_lacks_is_one_line_before_training():
    with pytest.raises(ConfigError, match="stages.policy.trainer.accelerator: 'gpu' asked for"):
        resolve_config("frozenlake-bc", ["stages.policy.trainer.accelerator=gpu"])
    with pytest.raises(ConfigError, match="must be one of auto, cpu"):
        resolve_config("frozenlake-bc", ["stages.value.trainer.accelerator=tpu"])
