"""Making environments by id: d2t2's own (:func:`d2t2.envs.register_envs`) and
gymnasium-robotics' mazes, registered on first use and made quietly.

Every layer that builds an env (collection recipes, data preparation, evaluation) goes through
here, so registration lives in one place.
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
import warnings
from collections.abc import Callable
from typing import Any

import gymnasium as gym

from d2t2.envs import _ENVS, register_envs
from d2t2.errors import ConfigError


def register_robotics() -> None:
    """Register gymnasium-robotics' environments (PointMaze, AntMaze, ...), quietly: its import
    prints a notice about Adroit reward versions to stderr, which would interleave with the
    progress bar. Raises ImportError when gymnasium-robotics is not installed."""
    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        import gymnasium_robotics  # optional (PointMaze only) and slow: imported on first use

        gym.register_envs(gymnasium_robotics)


def ensure_registered(env_id: str) -> None:
    """Register what ``env_id`` needs; :class:`ConfigError` for an id nobody registers."""
    register_envs()
    if env_id in gym.registry:
        return
    # gymnasium-robotics registers its ids only once imported.
    with contextlib.suppress(ImportError):
        register_robotics()
    if env_id not in gym.registry:
        raise ConfigError(
            f"unknown environment id {env_id!r}: it is not registered with gymnasium (d2t2's "
            f"own: {', '.join(_ENVS)}; PointMaze needs gymnasium-robotics)"
        )


def _made(env_id: str, **kwargs: Any) -> gym.Env:
    """``gym.make`` with warnings silenced, then the maze's scratch MJCF file removed.

    gymnasium-robotics (1.4.2, the newest release) writes every maze env's model to a new
    ``ant_maze<time>.xml`` in the temp folder and never deletes it: one file per env made,
    thousands per benchmark. MuJoCo has read it by the time ``gym.make`` returns, so it goes now
    (upstream deletes it on ``close()`` since Farama-Foundation/Gymnasium-Robotics#308, not yet
    released).
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make(env_id, **kwargs)
    scratch = getattr(env.unwrapped, "tmp_xml_file_path", None)
    if isinstance(scratch, str) and os.path.dirname(scratch) == tempfile.gettempdir():
        with contextlib.suppress(OSError):
            os.remove(scratch)
    return env


def make_env(env_id: str, **kwargs: Any) -> gym.Env:
    """``gym.make(env_id, **kwargs)`` after :func:`ensure_registered`, made by :func:`_made`."""
    ensure_registered(env_id)
    return _made(env_id, **kwargs)


def _short(value: Any, limit: int = 300) -> str:
    """``str(value)`` cut to ``limit`` characters: an error stays one readable line even for a
    kwarg of megabytes."""
    text = str(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def make_env_fn(
    env_id: str, kwargs: dict[str, Any], max_episode_steps: int | None
) -> Callable[[], gym.Env]:
    """A factory for one (sub-)environment; raises :class:`ConfigError` now, not in a worker."""
    ensure_registered(env_id)
    if kwargs.get("render_mode") == "human":
        # a window per sub-environment: fails on a headless machine, and nothing here renders
        raise ConfigError(
            f"environment {env_id!r}: render_mode 'human' opens windows; d2t2 runs envs "
            "headless (drop render_mode, or use 'rgb_array')"
        )
    extra = {"max_episode_steps": max_episode_steps} if max_episode_steps else {}

    def make() -> gym.Env:
        return _made(env_id, **kwargs, **extra)

    try:
        make().close()
    except (TypeError, ValueError, gym.error.Error) as err:
        raise ConfigError(
            f"cannot make environment {env_id!r} with {_short(kwargs)}: {_short(err)}"
        ) from None
    return make


__all__ = ["ensure_registered", "make_env", "make_env_fn", "register_robotics"]
