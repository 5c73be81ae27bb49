"""What a product was made from, by content: a product (an encoded-dataset cache, an RL seed, a
ledger line) records the content identity of its inputs (`content_id`: the SHA-256 of a file's
bytes, never its path or mtime), and a consumer compares the record with the inputs it is
given (`check_made_from`), so that a product is used only with the inputs it was made from,
and a copied or moved input is still the same input.
"""

from __future__ import annotations

import os
from pathlib import Path

from qsgf.atomic import sha256_of

_known: dict[tuple, str] = {}  # (path, size, mtime_ns, inode) -> hash: a file is hashed once per process


def content_id(path: str | os.PathLike) -> str:
    """ "sha256:<hex>" of the file at `path`."""
    path = Path(path).resolve()
    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns, st.st_ino)
    if key not in _known:
        _known[key] = "sha256:" + sha256_of(path)
    return _known[key]


def check_made_from(product: str | os.PathLike, recorded: dict, current: dict, hint: str) -> None:
    """A one-line ValueError naming `product` and the inputs whose identities differ between
    `recorded` (what it was made from) and `current` (what it would be used with)."""
    differ = sorted(k for k in recorded.keys() | current.keys() if recorded.get(k) != current.get(k))
    if differ:
        said = "; ".join(f"{k} {str(recorded.get(k))[:19]}... then, {str(current.get(k))[:19]}... now" for k in differ)
        raise ValueError(f"{product} was made from other inputs ({said}): {hint}")
