"""Simulator adapters: every simulator's conventions converted once, here, into one
multi-view observation type (docs/DESIGN.md, "Conventions")."""

from qsgf.envs.base import EnvAdapter, MultiViewObservation, SegmentationTable, make_env, known_envs

__all__ = ["EnvAdapter", "MultiViewObservation", "SegmentationTable", "make_env", "known_envs"]
