"""Train a tiny policy stage with Lightning DDP on CPU (gloo), 2 processes; run as a script.

    python tests/ddp_policy.py OUT_DIR

``tests/test_deploy.py`` runs it. Lightning's ``ddp`` strategy starts the other rank by running
this same file again (with ``LOCAL_RANK`` set), so the training code has to live in a real file,
not in the test. Each rank writes ``OUT_DIR/rank<r>.json``: the world size it saw, a digest of
its parameters before and after training (each rank starts from a *different* random init, so
equal digests afterwards show that DDP broadcast and all-reduced them), the sampler Lightning
put in front of the data module's ``StepSampler`` and a digest of every training batch it saw.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # `tests.` imports, in every rank

import lightning as L  # noqa: E402
import torch  # noqa: E402
from lightning.pytorch.callbacks import Callback  # noqa: E402

from d2t2.data.datamodule import TrajectoryDataModule  # noqa: E402
from d2t2.stages import PolicyStage  # noqa: E402
from tests.batches import random_trajectories  # noqa: E402

MAX_STEPS = 3
BATCHES_PER_EPOCH = 2 * MAX_STEPS  # split over 2 ranks: one epoch of MAX_STEPS steps each


def digest(tensors) -> str:
    h = hashlib.sha256()
    for t in tensors:
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


class Record(Callback):
    """What this rank saw: every training batch and the sampler around the StepSampler."""

    def __init__(self) -> None:
        self.batches: list[str] = []
        self.sampler = ""

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        self.batches.append(digest([batch["observations"], batch["actions"]]))
        self.sampler = type(trainer.train_dataloader.sampler).__name__


def main(out: Path) -> None:
    torch.set_num_threads(1)
    rank = int(os.environ.get("LOCAL_RANK", "0"))
    torch.manual_seed(1000 + rank)  # a different init on each rank: DDP must make them agree

    store = random_trajectories(discrete=True, obs_dim=3, action_dim=2, n_episodes=8, length=6)
    dm = TrajectoryDataModule.from_trajectories(
        store,
        context_length=3,
        batch_size=4,
        val_fraction=0.0,
        seed=0,
        batches_per_epoch=BATCHES_PER_EPOCH,
    )
    model = PolicyStage(
        3,
        2,
        True,
        conditioning="rtg",
        context_length=3,
        n_embd=16,
        n_layer=1,
        n_head=2,
        dropout=0.0,
        max_timestep=10,
        warmup_steps=1,
        lr=1e-2,
    )
    before = digest(model.parameters())
    record = Record()
    trainer = L.Trainer(
        accelerator="cpu",
        devices=2,
        strategy="ddp",
        max_steps=MAX_STEPS,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=0,
        callbacks=[record],
    )
    trainer.fit(model, datamodule=dm)
    result = {
        "global_rank": trainer.global_rank,
        "world_size": trainer.world_size,
        "global_step": trainer.global_step,
        "strategy": type(trainer.strategy).__name__,
        "backend": torch.distributed.get_backend() if torch.distributed.is_initialized() else None,
        "params_before": before,
        "params_after": digest(model.parameters()),
        "sampler": record.sampler,
        "batches": record.batches,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / f"rank{trainer.global_rank}.json").write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
