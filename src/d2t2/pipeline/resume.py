"""Exact resumption of an interrupted stage: what a Lightning checkpoint leaves out.

Lightning restores the weights, the optimiser, the schedulers and the loop counters. The batches
after a checkpoint also depend on where the epoch's sampler was and on the global generators
(dropout, the VAE's reparameterised draws, the time-aware critic's sampled steps), which
Lightning's loops draw from too (every new DataLoader iterator takes a seed from torch's), so
their state at the checkpoint is not their state at the next training step when an epoch ends
in between. This callback writes the generators' states as the first training step after each
checkpoint starts (``random_state.pt`` beside the checkpoints), and a resumed fit restores them
there and starts the sampler at the restored step: the resumed stage ends with an uninterrupted
run's weights (issue 32, item 4; tests/test_pipeline.py).
"""

from __future__ import annotations

import logging
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lightning.pytorch.callbacks import Callback

from d2t2.home import atomic_path

log = logging.getLogger("d2t2")


def random_states() -> dict[str, Any]:
    """torch's, NumPy's and Python's global generator states as tensors and plain numbers
    (a file loaded with ``weights_only`` holds nothing else)."""
    # the legacy global generator: the one seed_everything seeds and any library may draw from
    kind, keys, position, has_gauss, cached = np.random.get_state()  # noqa: NPY002
    version, python_state, gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": kind,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "position": int(position),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": {"version": version, "state": list(python_state), "gauss": gauss},
    }


def set_random_states(states: dict[str, Any]) -> None:
    torch.set_rng_state(states["torch"])
    n = states["numpy"]
    legacy = (n["kind"], n["keys"].numpy().astype(np.uint32), n["position"], n["has_gauss"])
    np.random.set_state((*legacy, n["cached_gaussian"]))  # noqa: NPY002
    p = states["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss"]))


class ExactResume(Callback):
    """Keeps ``checkpoint_dir/random_state.pt`` in step with the checkpoints there and restores
    it when a fit resumes. ``exact`` after a resumed fit: whether the states were there (a
    crash between a checkpoint and the next step leaves the previous ones)."""

    def __init__(self, checkpoint_dir: Path) -> None:
        self.path = Path(checkpoint_dir) / "random_state.pt"
        self.exact: bool | None = None
        self._resuming = False
        self._checkpoint_step: int | None = None

    def on_train_start(self, trainer, pl_module) -> None:
        self._resuming = trainer.ckpt_path is not None
        if self._resuming:
            # one batch is one optimiser step for every stage: the step is the batch to resume at
            trainer.train_dataloader.sampler.resume_at(trainer.global_step)

    def on_save_checkpoint(self, trainer, pl_module, checkpoint) -> None:
        self._checkpoint_step = trainer.global_step

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        step = trainer.global_step
        if self._resuming:
            self._resuming = False
            self.exact = self._restore(step)
        if self._checkpoint_step == step:
            self._checkpoint_step = None
            with atomic_path(self.path) as tmp:
                torch.save({"step": step, "states": random_states()}, tmp)

    def _restore(self, step: int) -> bool:
        saved = None
        if self.path.is_file():
            try:
                saved = torch.load(self.path, map_location="cpu", weights_only=True)
            except Exception as err:  # a torn or foreign file: resume all the same, not exactly
                log.warning("d2t2: %s is unreadable (%s)", self.path, err)
        if not isinstance(saved, dict) or saved.get("step") != step:
            log.warning(
                "d2t2: no random state saved at step %d in %s; the resumed training's weights "
                "will differ from an uninterrupted run's",
                step,
                self.path.parent,
            )
            return False
        set_random_states(saved["states"])
        return True
