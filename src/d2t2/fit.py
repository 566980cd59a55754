"""``d2t2 fit``: any single stage through LightningCLI (fit / validate / test).

    d2t2 fit --config conf/fit/frozenlake-value.yaml
    d2t2 fit --config my.yaml --trainer.max_steps 200 --model.init_args.lr 1e-3
    d2t2 fit validate --config my.yaml --ckpt_path last
    d2t2 fit --model PolicyStage --print_config

The model is any stage of :data:`d2t2.stages.STAGES`, named by its class name; the data is the
shared :class:`~d2t2.data.TrajectoryDataModule`. Every ``d2t2 run`` writes a ready ``fit.yaml``
beside each stage it trains (same dataset, same labels, same hyperparameters), so one stage of a
pipeline can be retrained or inspected alone.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from d2t2.errors import ConfigError

SUBCOMMANDS = ("fit", "validate", "test", "predict")


def allowed_class_paths() -> set[str]:
    """The names a config may give ``model.class_path``: registry classes, short or full."""
    from d2t2.stages import STAGES

    names = set()
    for cls in STAGES.values():
        names.update(
            {cls.__name__, f"{cls.__module__}.{cls.__name__}", f"d2t2.stages.{cls.__name__}"}
        )
    return names


def check_class_paths(argv: Sequence[str]) -> None:
    """Refuse a ``class_path`` outside the stage registry before jsonargparse imports it."""
    import yaml

    allowed = allowed_class_paths()
    values: list[tuple[str, str]] = []
    args = list(argv)
    for i, arg in enumerate(args):
        if arg in ("--model", "--model.class_path") and i + 1 < len(args):
            values.append(("--model", args[i + 1]))
        elif arg.startswith(("--model=", "--model.class_path=")):
            values.append(("--model", arg.split("=", 1)[1]))
        elif arg in ("--config", "-c") and i + 1 < len(args):
            path = Path(args[i + 1])
            if not path.is_file():
                raise ConfigError(f"{path}: config file not found")
            try:
                loaded = yaml.safe_load(path.read_text()) or {}
            except yaml.YAMLError as err:
                raise ConfigError(f"{path}: not valid YAML ({str(err).splitlines()[0]})") from None
            model = loaded.get("model") if isinstance(loaded, dict) else None
            if isinstance(model, dict) and "class_path" in model:
                values.append((str(path), str(model["class_path"])))
            elif isinstance(model, str):
                values.append((str(path), model))
    for where, value in values:
        if value.startswith("{") or value.endswith((".yaml", ".yml")):
            continue  # an inline or file config for the model: jsonargparse re-checks its class
        if value not in allowed:
            raise ConfigError(
                f"{where}: model {value!r} is not a d2t2 stage (choose one of "
                f"{', '.join(sorted(c for c in allowed if '.' not in c))})"
            )


def run_fit_cli(argv: Sequence[str]) -> int:
    """Run LightningCLI with the stage registry as models and the shared DataModule."""
    args = list(argv)
    subcommand = args.pop(0) if args and args[0] in SUBCOMMANDS else "fit"
    check_class_paths(args)

    import torch
    from lightning.pytorch.cli import LightningCLI

    from d2t2.data.datamodule import TrajectoryDataModule
    from d2t2.stages.common import StageModule

    torch.set_flush_denormal(True)  # Adam's moments go denormal on CPUs and slow steps ~5x

    class StageCLI(LightningCLI):
        def before_fit(self) -> None:
            # Lightning's default logger (TensorBoard/CSV) becomes the MLflow run every d2t2
            # fit is tracked in; a logger the user chose with --trainer.logger is left alone.
            if self.config[self.subcommand]["trainer"].get("logger") in (None, True):
                from d2t2.tracking import fit_logger

                text = self.parser.dump(self.config, skip_none=False)
                self.trainer.logger = fit_logger(type(self.model).__name__, text)

    StageCLI(
        StageModule,
        TrajectoryDataModule,
        subclass_mode_model=True,
        args=[subcommand, *args],
        parser_kwargs={"parser_mode": "omegaconf", "prog": "d2t2 fit"},
        save_config_callback=None,  # the resolved config goes to the MLflow run instead
        auto_configure_optimizers=False,
        seed_everything_default=0,
    )
    return 0


def main() -> None:  # pragma: no cover - `python -m d2t2.fit` (torchrun launches this)
    from d2t2.cli import main as cli_main

    sys.exit(cli_main(["fit", *sys.argv[1:]]))  # expected errors as one line, exit code 2


if __name__ == "__main__":  # pragma: no cover
    main()
