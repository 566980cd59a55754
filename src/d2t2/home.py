"""Where d2t2 keeps its files, and how it writes them: the home folder, locks, digests, atomic
writes and the names that become paths.

Every file the project writes goes through :func:`atomic_path` (or the helpers built on it): the
bytes go to a temporary sibling and are renamed into place, so a kill at any moment leaves either
the old file or the new one, never a truncated one. Names that come from configs, manifests or
the command line and end up in a path are checked by :func:`safe_name`, and :func:`inside` makes
sure a path built from them stays under its root.

Nothing here imports torch, Lightning or MLflow: every layer may use it.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from d2t2.errors import ConfigError

#: Names that become one path component: letters, digits, '.', '_', '-', not starting with '.'.
NAME_PATTERN = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9._-]*$")
DIGEST_LENGTH = 16


def d2t2_home() -> Path:
    """Where stage caches, bundles and evaluation results live: ``$D2T2_HOME``, default
    ``./.d2t2``."""
    return Path(os.environ.get("D2T2_HOME", ".d2t2")).resolve()


# --- digests -------------------------------------------------------------------------------


def config_hash(*parts: Any) -> str:
    """A stable digest of JSON-able parts (16 hex digits of SHA-256 over their canonical JSON):
    the cache key of a stage, the identity of an evaluation config, a dataset id's suffix."""
    text = json.dumps(parts, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:DIGEST_LENGTH]


def arrays_digest(*arrays: Any) -> str:
    """SHA-256 over the raw bytes of numpy arrays (16 hex digits)."""
    h = hashlib.sha256()
    for array in arrays:
        h.update(np.ascontiguousarray(array).view(np.uint8))
    return h.hexdigest()[:DIGEST_LENGTH]


# --- locks ---------------------------------------------------------------------------------


@contextlib.contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``<path>.lock`` (processes on this machine, or on a shared
    filesystem): concurrent trials of a sweep make a dataset or train a stage once."""
    from filelock import FileLock  # only once a lock is taken: every command imports home

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(path) + ".lock"):
        yield


# --- atomic writes -------------------------------------------------------------------------


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: tempfile makes its files 0600 and folders 0700; what is renamed into place gets the modes
#: open() / mkdir() would have given, so a result or a bundle is as readable as any other file
#: (read once: setting the umask to read it is not thread-safe)
FILE_MODE, DIR_MODE = 0o666 & ~_umask(), 0o777 & ~_umask()


@contextlib.contextmanager
def atomic_path(path: Path, suffix: str = "") -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed onto ``path`` when the block ends
    without an exception, removed otherwise. ``suffix`` keeps an extension that a writer
    insists on (``np.savez`` appends ``.npz`` to names without it)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix + ".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: Path, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def atomic_write_json(path: Path, obj: Any) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")


def atomic_savez(path: Path, **arrays: Any) -> Path:
    """``np.savez`` into place atomically (a kill never leaves a truncated zip)."""
    with atomic_path(path, suffix=".npz") as tmp, tmp.open("wb") as fh:
        np.savez(fh, **arrays)
    return Path(path)


@contextlib.contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """A fresh temporary folder beside ``path`` to fill; when the block succeeds it replaces
    ``path``. An existing folder is first renamed to ``.NAME.old`` and removed only once the new
    one is in place; a kill between the two renames leaves ``path`` missing and the old folder
    at ``.NAME.old``, which the next :func:`atomic_dir` (or :func:`recover_dir`) of the same path
    puts back. Never half a new folder at ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recover_dir(path)
    old = path.with_name(f".{path.name}.old")
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, DIR_MODE)
        if path.exists():
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def recover_dir(path: Path) -> None:
    """Put back the folder an interrupted :func:`atomic_dir` moved aside."""
    path = Path(path)
    old = path.with_name(f".{path.name}.old")
    if old.exists() and not path.exists():
        os.replace(old, path)


# --- names that become paths ---------------------------------------------------------------


def safe_name(name: Any, what: str) -> str:
    """``name`` if it can be one path component (``[A-Za-z0-9._-]``, no separators, not ``.``
    or ``..``), else a :class:`ConfigError` naming ``what`` it is."""
    text = str(name)
    if not NAME_PATTERN.match(text) or text in (".", ".."):
        raise ConfigError(
            f"{what} {text!r} is not a valid name: use letters, digits, '.', '_' and '-' only "
            "(no path separators, not starting with '.')"
        )
    return text


def inside(root: Path, *parts: str) -> Path:
    """``root / parts...`` resolved, refused unless it lies under ``root`` (resolved too)."""
    base = Path(root).resolve()
    target = base.joinpath(*parts).resolve()
    if not target.is_relative_to(base):
        raise ConfigError(f"{'/'.join(parts)!r} leaves {base}; names must stay under it")
    return target


__all__ = [
    "arrays_digest",
    "atomic_dir",
    "atomic_path",
    "atomic_savez",
    "atomic_write_json",
    "atomic_write_text",
    "config_hash",
    "recover_dir",
    "d2t2_home",
    "file_lock",
    "inside",
    "safe_name",
]
