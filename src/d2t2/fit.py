"""``d2t2 fit``: any single stage through LightningCLI (fit / validate / test).

    d2t2 fit --config .d2t2/stages/value/<key>/fit.yaml     # what `d2t2 run` wrote
    d2t2 fit --config my.yaml --trainer.max_steps 200 --model.init_args.lr 1e-3
    d2t2 fit validate --config my.yaml --ckpt_path last
    d2t2 fit --model PolicyStage --print_config

The model is any stage of :data:`d2t2.stages.STAGES`, named by its class name; the data is the
shared :class:`~d2t2.data.TrajectoryDataModule`. Every ``d2t2 run`` writes a ready ``fit.yaml``
beside each stage it trains (same dataset, same labels, same hyperparameters), so one stage of a
pipeline can be retrained or inspected alone.
"""

from __future__ import annotations

import importlib.util
import re
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

from d2t2.errors import ConfigError, run_guarded
from d2t2.tracking import fit_logger

# torch, lightning, yaml and the stage registry (torch) are imported inside the functions, once
# a command needs them: importing this module stays light.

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


#: Classes other than the model a config may name: Lightning's own and d2t2's.
ALLOWED_PREFIXES = ("lightning.", "d2t2.")
#: Lightning classes that call whatever callable a config hands them
CALLING_CLASSES = ("LambdaCallback",)
#: ``${name:...}``: an OmegaConf resolver (``oc.env`` reads the environment, ``oc.decode`` parses)
RESOLVER = re.compile(r"\$\{\s*[\w.]+\s*:")
#: a dotted Python name (``builtins.print``): what jsonargparse imports for a callable argument
DOTTED_NAME = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)+$")
#: what a dotted value ending so names: a file, not code
FILE_SUFFIXES = {
    "npz",
    "npy",
    "ckpt",
    "pt",
    "pth",
    "safetensors",
    "yaml",
    "yml",
    "json",
    "csv",
    "txt",
    "log",
    "hdf5",
    "h5",
    "db",
    "png",
    "pkl",
}
#: Trainer arguments that take classes (jsonargparse builds them from a class_path).
CLASS_KEYS = ("callbacks", "logger", "plugins", "profiler", "strategy")


def _options(argv: Sequence[str]) -> list[tuple[str, str]]:
    """(option, value) pairs of ``--opt value`` and ``--opt=value`` forms (``+=`` kept)."""
    out, args = [], list(argv)
    for i, arg in enumerate(args):
        if not arg.startswith("-"):
            continue
        if "=" in arg:
            key, value = arg.split("=", 1)
            out.append((key.removesuffix("+"), value))
        elif i + 1 < len(args) and not args[i + 1].startswith("-"):
            out.append((arg, args[i + 1]))
    return out


def _load_yaml(text_or_path: str, where: str):
    """A config value that is a YAML file, or inline YAML (``{...}``); None otherwise."""
    import yaml

    path = Path(text_or_path)
    text = None
    if text_or_path.endswith((".yaml", ".yml")) or (len(text_or_path) < 4096 and path.is_file()):
        if not path.is_file():
            raise ConfigError(f"{where}: config file {path} not found")
        text = path.read_text()
    elif text_or_path.lstrip().startswith(("{", "[")):
        text = text_or_path
    if text is None:
        return None
    try:
        return yaml.safe_load(text) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"{where}: not valid YAML ({str(err).splitlines()[0]})") from None


def _class_paths(node, key_path: tuple[str, ...]) -> list[tuple[tuple[str, ...], str]]:
    """Every class a config names: ``class_path`` entries and dotted names given to a
    class-taking trainer argument, with where they sit."""
    found = []
    if isinstance(node, dict):
        for key, value in node.items():
            here = (*key_path, str(key))
            if key == "class_path":
                found.append((key_path, str(value)))
            elif key in CLASS_KEYS and isinstance(value, str) and "." in value:
                found.append((here, value))
            else:
                found.extend(_class_paths(value, here))
    elif isinstance(node, list):
        for item in node:
            if isinstance(item, str) and key_path and key_path[-1] in CLASS_KEYS and "." in item:
                found.append((key_path, item))
            else:
                found.extend(_class_paths(item, key_path))
    return found


def _strings(node, key_path: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], str]]:
    """Every string value of a loaded config, with where it sits, but the class names
    (``class_path`` and the class-taking trainer arguments: :func:`check_class_paths` checks
    those against the allow-list)."""
    if isinstance(node, dict):
        for key, value in node.items():
            if key == "class_path" or (key in CLASS_KEYS and isinstance(value, str)):
                continue
            if key in CLASS_KEYS and isinstance(value, list):  # class names, or their configs
                value = [item for item in value if not isinstance(item, str)]
            yield from _strings(value, (*key_path, str(key)))
    elif isinstance(node, list):
        for item in node:
            yield from _strings(item, key_path)
    elif isinstance(node, str):
        yield key_path, node


def _imports_code(value: str) -> bool:
    """A dotted name of an importable module's attribute outside Lightning and d2t2. A file
    name is not (``test.npz``: the stdlib has a module ``test``, a dataset file has a data
    suffix), nor a name whose first part no installed module has (``last.ckpt``)."""
    if not DOTTED_NAME.match(value) or value.startswith(ALLOWED_PREFIXES):
        return False
    if value.rpartition(".")[2].lower() in FILE_SUFFIXES or Path(value).exists():
        return False
    return importlib.util.find_spec(value.split(".")[0]) is not None


def check_values(option: str, strings) -> None:
    """Refuse what would run code or read the environment through a value: resolvers
    (``${oc.env:...}``), and dotted names of code outside Lightning and d2t2 (jsonargparse
    imports them for callable arguments)."""
    for where, value in strings:
        at = ".".join(where) or option
        if RESOLVER.search(value):
            raise ConfigError(
                f"{option}: {at} calls a resolver ({value[:60]!r}); fit configs take plain "
                "values: write the value itself"
            )
        if _imports_code(value):
            raise ConfigError(
                f"{option}: {at} names code outside Lightning and d2t2 ({value!r}); only "
                "Lightning's (lightning.*) and d2t2's own classes are allowed"
            )


def check_class_paths(argv: Sequence[str]) -> None:
    """Refuse, before jsonargparse imports anything, a model outside the stage registry and any
    other class that is not Lightning's or d2t2's own - in every form a LightningCLI config can
    take: ``--config FILE`` / ``--config=FILE`` / ``-c``, a file or inline YAML given to any
    option, ``--model NAME``, ``--trainer.callbacks``, ``--trainer.logger``, ... ``.class_path``."""
    allowed = allowed_class_paths()
    named: list[tuple[str, tuple[str, ...], str]] = []
    for option, value in _options(argv):
        prefix = tuple(p for p in option.lstrip("-").split(".") if p not in ("", "config", "c"))
        loaded = _load_yaml(value, option)
        if loaded is not None:
            check_values(option, _strings(loaded, prefix))
            named.extend((option, prefix + where, cls) for where, cls in _class_paths(loaded, ()))
        elif option.endswith(".class_path") or (prefix and prefix[-1] in ("model", *CLASS_KEYS)):
            where = prefix[:-1] if option.endswith(".class_path") else prefix
            named.append((option, where, value))
        else:
            check_values(option, [(prefix, value)])
    for option, where, cls in named:
        if "${" in cls:
            # resolved only later, by jsonargparse: it could name any class
            raise ConfigError(
                f"{option}: {'.'.join(where) or 'a class'} is an interpolation ({cls!r}); name "
                "the class itself"
            )
        if cls.rpartition(".")[2] in CALLING_CLASSES:
            raise ConfigError(
                f"{option}: {cls!r} calls any callable a config gives it; it is not allowed"
            )
        if where[:1] == ("model",) and len(where) == 1:
            if cls not in allowed:
                raise ConfigError(
                    f"{option}: model {cls!r} is not a d2t2 stage (choose one of "
                    f"{', '.join(sorted(c for c in allowed if '.' not in c))})"
                )
        elif "." in cls and not cls.startswith(ALLOWED_PREFIXES):
            raise ConfigError(
                f"{option}: {'.'.join(where) or 'a class'} names {cls!r}; only Lightning's "
                "(lightning.*) and d2t2's own classes are allowed"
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
    sys.exit(run_guarded(lambda: run_fit_cli(sys.argv[1:])))  # expected errors: one line, 2


if __name__ == "__main__":  # pragma: no cover
    main()
