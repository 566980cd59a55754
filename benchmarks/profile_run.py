"""Where the time of one ``d2t2 run`` goes, and what thread count each part wants (issue 15).

    python benchmarks/profile_run.py EXPERIMENT [--threads 1,2] [--set KEY=VALUE ...] [--out F]

For each thread count, one ``run_pipeline(EXPERIMENT)`` on fresh folders (dataset made, every
stage trained, the bundle evaluated, logged and registered; default budgets unless ``--set``),
timed by part: the dataset, each stage's training (``Trainer.fit``), each stage's label pass,
the evaluation and the rest (export, MLflow). The thread count is the ``torch_threads`` config
key for training; the rollouts, which the pipeline runs on one thread, run at the same count
here (the evaluation row is what that choice rests on).

Each stage's fit is split into model work (wall time inside ``training_step``, ``backward``
and the optimiser's ``step``, counted once where they nest: Lightning's closure runs the first
two inside the third), the data loader's ``__next__`` and the rest (Lightning's loop and hooks,
metric logging, checkpoints, validation): the per-step overhead the issue asks to remove. The
timers wrap Python calls only, so unlike a profiler they do not slow the code they measure.

Prints a table and writes ``benchmarks/results/profile_EXPERIMENT.json`` (or ``--out``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

from bench_output import write_result  # noqa: E402

#: where a run writes: pointed at a fresh folder by :func:`fresh_home`
RUN_ENV = ("D2T2_HOME", "MINARI_DATASETS_PATH", "MLFLOW_TRACKING_URI", "D2T2_OFFLINE")


@contextmanager
def fresh_home():
    """The stage cache, datasets and MLflow store in a new temporary folder, for one block."""
    with tempfile.TemporaryDirectory(prefix="d2t2-profile-") as tmp:
        root = Path(tmp)
        saved = {k: os.environ.get(k) for k in RUN_ENV}
        os.environ["D2T2_HOME"] = str(root / "home")
        os.environ["MINARI_DATASETS_PATH"] = str(root / "minari")
        os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{root / 'mlflow.db'}"
        os.environ["D2T2_OFFLINE"] = "1"
        try:
            yield root
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


class Patches:
    """Functions replaced by wrappers of them, put back by :meth:`restore`."""

    def __init__(self):
        self._undo = []

    def patch(self, owner, attr: str, make_wrapper) -> None:
        original = getattr(owner, attr)
        setattr(owner, attr, make_wrapper(original))
        self._undo.append((owner, attr, original))

    def restore(self) -> None:
        for owner, attr, original in reversed(self._undo):
            setattr(owner, attr, original)
        self._undo.clear()


class PartTimer(Patches):
    """Wall time of named parts, by wrapping the functions the pipeline calls."""

    def __init__(self):
        super().__init__()
        self.parts: dict[str, float] = {}

    def wrap(self, owner, attr: str, name) -> None:
        def make_wrapper(original):
            def timed(*args, **kwargs):
                label = name(*args, **kwargs) if callable(name) else name
                start = time.perf_counter()
                try:
                    return original(*args, **kwargs)
                finally:
                    self.parts[label] = self.parts.get(label, 0.0) + time.perf_counter() - start

            return timed

        self.patch(owner, attr, make_wrapper)


@contextmanager
def rollout_threads(threads: int):
    """The rollouts at ``threads`` instead of the one thread evaluation pins them to."""
    import torch

    import d2t2.evaluation.rollout as rollout

    @contextmanager
    def these_threads():
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            yield
        finally:
            torch.set_num_threads(before)

    original = rollout.one_thread
    rollout.one_thread = these_threads
    try:
        yield
    finally:
        rollout.one_thread = original


def timed_run(experiment: str, overrides: dict, smoke: bool = False) -> dict:
    import lightning as L

    import d2t2.pipeline.dataset as dataset
    import d2t2.pipeline.run as run
    import d2t2.pipeline.stage_runner as runner

    timer = PartTimer()
    timer.wrap(dataset, "prepare_data", "dataset")
    timer.wrap(L.Trainer, "fit", lambda trainer, module, **_: f"fit {type(module).__name__}")
    timer.wrap(runner, "_cached_labels", lambda path, compute: f"labels {path.parent.parent.name}")
    timer.wrap(run, "evaluate_pipeline_bundle", "evaluation")
    try:
        with model_work_timers() as (model, loading):
            start = time.perf_counter()
            result = run.run_pipeline(experiment, overrides, smoke=smoke, progress=False)
            total = time.perf_counter() - start
    finally:
        timer.restore()
    parts = dict(timer.parts)
    parts["rest (export, MLflow, setup)"] = total - sum(parts.values())
    fits = sum(v for k, v in parts.items() if k.startswith("fit "))
    # the evaluation's and the labels' forwards do not go through training_step
    fit_split = {
        "model work (training_step, backward, optimiser step)": model.seconds,
        "data loader": loading.seconds,
        "the rest of fit (Lightning loop and hooks, logging, checkpoints, validation)": fits
        - model.seconds
        - loading.seconds,
    }
    stage_metrics = {name: stage.metrics for name, stage in result.stages.items()}
    metrics = result.evaluation.metrics if result.evaluation else {}
    return {
        "total_s": total,
        "parts_s": parts,
        "fit_split_s": fit_split,
        "stage_metrics": stage_metrics,
        "metrics": dict(metrics),
    }


class NestedTimer(Patches):
    """Wall time spent inside any of the wrapped calls, counted once where they nest."""

    def __init__(self):
        super().__init__()
        self.seconds = 0.0
        self._depth = 0
        self._start = 0.0

    def wrap(self, owner, attr: str) -> None:
        def make_wrapper(original):
            def timed(*args, **kwargs):
                if self._depth == 0:
                    self._start = time.perf_counter()
                self._depth += 1
                try:
                    return original(*args, **kwargs)
                finally:
                    self._depth -= 1
                    if self._depth == 0:
                        self.seconds += time.perf_counter() - self._start

            return timed

        self.patch(owner, attr, make_wrapper)


@contextmanager
def model_work_timers():
    """(model work, data loading) timers over every stage's training_step, backward and the
    optimisers' step; the data loader's ``__next__``."""
    import torch
    from torch.utils.data.dataloader import _BaseDataLoaderIter

    from d2t2.stages import STAGES

    model, loading = NestedTimer(), NestedTimer()
    for stage_cls in set(STAGES.values()):
        model.wrap(stage_cls, "training_step")
    model.wrap(torch.Tensor, "backward")
    for optimiser in (torch.optim.AdamW, torch.optim.Adam):
        model.wrap(optimiser, "step")
    loading.wrap(_BaseDataLoaderIter, "__next__")
    try:
        yield model, loading
    finally:
        model.restore()
        loading.restore()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("experiment")
    parser.add_argument("--threads", default="1,2", help="comma-separated torch thread counts")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--out", default=None, help="the JSON file (default: see above)")
    parser.add_argument(
        "--quick", action="store_true", help="seconds: a --smoke run on one thread, nothing written"
    )
    args = parser.parse_args()
    if args.quick:
        args.threads = "1"

    import torch

    from d2t2.config.load import parse_overrides

    base = parse_overrides(args.set)
    out = {
        "experiment": args.experiment,
        "overrides": base,
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "runs": {},
    }
    for threads in [int(t) for t in args.threads.split(",")]:
        overrides = {**base, "torch_threads": threads}
        load = os.getloadavg()[0]
        with fresh_home(), rollout_threads(threads):
            row = timed_run(args.experiment, overrides, smoke=args.quick)
        row["load_before"] = load
        out["runs"][str(threads)] = row
        print(f"threads {threads}: {row['total_s']:.1f} s (load {load:.2f})", flush=True)
    parts = sorted({p for r in out["runs"].values() for p in r["parts_s"]})
    counts = list(out["runs"])
    print("\n| part | " + " | ".join(f"{t} thread(s)" for t in counts) + " |")
    print("|---|" + "---|" * len(counts))
    for part in parts:
        cells = [f"{out['runs'][t]['parts_s'].get(part, 0.0):.1f} s" for t in counts]
        print(f"| {part} | " + " | ".join(cells) + " |")
    print("| **total** | " + " | ".join(f"{out['runs'][t]['total_s']:.1f} s" for t in counts))
    print("\nwhere the fits' time goes:")
    for t in counts:
        split = out["runs"][t]["fit_split_s"]
        fits = sum(split.values())
        cells = ", ".join(f"{k} {v:.1f} s ({v / max(fits, 1e-9):.0%})" for k, v in split.items())
        print(f"  {t} thread(s): {cells}")
    write_result(out, f"profile_{args.experiment}.json", args)


if __name__ == "__main__":
    main()
