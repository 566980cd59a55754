"""The trajectory data layer: one flat store, its loaders, window sampling and the DataModule.

``TrajectoryDataModule`` is imported lazily so that ``d2t2 data info`` does not pay for
importing Lightning.
"""

from d2t2.data.npz import load_npz, save_npz
from d2t2.data.sources import load_minari, load_trajectories
from d2t2.data.trajectories import Trajectories, build_trajectories
from d2t2.data.windows import StepSampler, gather_transitions, gather_windows

__all__ = [
    "StepSampler",
    "Trajectories",
    "TrajectoryDataModule",
    "build_trajectories",
    "gather_transitions",
    "gather_windows",
    "load_minari",
    "load_npz",
    "load_trajectories",
    "save_npz",
]


def __getattr__(name: str):
    if name == "TrajectoryDataModule":
        from d2t2.data.datamodule import TrajectoryDataModule

        return TrajectoryDataModule
    raise AttributeError(f"module 'd2t2.data' has no attribute {name!r}")
