"""d2t2: Decision Transformer with Temporal Difference via Steering Guidance, as a training service.

Importing the package registers its gymnasium environments (``d2t2/StochasticFrozenLake-v0``,
``d2t2/Tailgate-v0``, ``d2t2/Gambling-v0``); nothing heavy (torch, lightning) is imported here.
"""

from importlib.metadata import PackageNotFoundError, version

from d2t2.envs import register_envs
from d2t2.errors import ConfigError, D2T2Error, DatasetError

try:
    __version__ = version("d2t2")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.0.0+unknown"

register_envs()

__all__ = ["ConfigError", "D2T2Error", "DatasetError", "__version__"]
