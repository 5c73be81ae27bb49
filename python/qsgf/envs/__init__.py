"""Simulator adapters: every simulator's conventions converted once, here, into one
multi-view observation type (docs/DESIGN.md, "Conventions").

- `base`: the observation type, the adapter Protocol, the ring cameras' names;
- `registry`: env id "simulator:Task" -> its `Simulator` record (traits) and adapter (`make_env`);
- `robosuite_adapter`, `maniskill_adapter`: the two simulators;
- `gym_env`: an adapter as a gymnasium environment (`MultiViewEnv`).
"""

from qsgf.envs.base import EnvAdapter, MultiViewObservation, SegmentationTable, ring_camera_names
from qsgf.envs.registry import Simulator, make_env, simulator

__all__ = ["EnvAdapter", "MultiViewObservation", "SegmentationTable", "make_env", "ring_camera_names", "Simulator", "simulator"]
