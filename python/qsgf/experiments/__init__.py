"""Experiments from one command (`qsgf experiment`): the paper's tables, ablations and curves."""
