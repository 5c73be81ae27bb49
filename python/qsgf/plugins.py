"""Registries that other packages extend: an entry point in group G (in that package's
pyproject.toml, `[project.entry-points."G"] name = "module:OBJECT"`) adds OBJECT under `name`
to the registry that reads G: "qsgf.algorithms" (qsgf.rl.algorithms.ALGORITHMS, an
`Algorithm`) and "qsgf.pretraining_methods" (qsgf.pretraining.methods.METHODS, a `Method`).
The configs built from those registries (RLConfig, PretrainConfig) then have the entry's
section, in every process that imports them (spawned workers too)."""

from __future__ import annotations


def plugins(group: str, kind: type, builtin: dict) -> dict:
    """The entries installed packages register under entry-point `group`, each a `kind`; a
    one-line error for one that is not, or whose name is taken."""
    from importlib.metadata import entry_points

    found = {}
    for point in entry_points(group=group):
        if point.name in builtin or point.name in found:
            raise ValueError(f"entry point {point.value!r} in {group!r}: the name {point.name!r} is taken")
        entry = point.load()
        if not isinstance(entry, kind):
            raise TypeError(f"entry point {point.value!r} in {group!r} is a {type(entry).__name__}, not a {kind.__name__}")
        found[point.name] = entry
    return found
