"""On-disk cache of slow results (tet meshes, eigenbases), keyed by content hashes.

The directory is ``cache_dir`` if given, else ``$HKSMOOTH_CACHE_DIR``, else
``$XDG_CACHE_HOME/hksmooth``, else ``~/.cache/hksmooth``; each kind of result
has its own subdirectory (``tetra/``, ``monotone/`` for the tet meshes'
monotone stiffnesses, ``eigen/``) and everything in it is safe
to delete at any time.  Entries are ``.npz`` files written atomically; a file
that cannot be read, or whose stored key differs, is ignored (and recomputed)
with a warning.  The cache is an optimisation only: failing to write it is a
warning, never an error.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

import numpy as np

__all__ = ["CACHE_ENV", "resolve_cache_dir", "content_key", "cache_path", "read_entry", "write_entry"]

logger = logging.getLogger(__name__)

#: environment variable naming the cache directory
CACHE_ENV = "HKSMOOTH_CACHE_DIR"


def resolve_cache_dir(path=None) -> Path:
    """The cache directory: ``path``, ``$HKSMOOTH_CACHE_DIR``, ``$XDG_CACHE_HOME/hksmooth`` or ``~/.cache/hksmooth``."""
    if path is not None:
        return Path(path)
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "hksmooth"


def content_key(meta: dict, *arrays) -> str:
    """SHA-256 of JSON metadata and the bytes (with dtype and shape) of arrays."""
    h = hashlib.sha256()
    h.update(json.dumps(meta, sort_keys=True).encode())
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def cache_path(directory, kind: str, key: str) -> Path:
    """Where the entry ``key`` of a kind (``'tetra'``, ``'eigen'``) lives."""
    return Path(directory) / kind / f"{key[:40]}.npz"


def read_entry(path: Path, key: str, what: str = "cache"):
    """The arrays of a cache entry as a dict, or None (missing, unreadable, other key)."""
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                raise ValueError("key mismatch")
            return {name: np.array(z[name]) for name in z.files if name != "key"}
    except Exception as exc:
        logger.warning("ignoring unreadable %s file %s (%s); computing again", what, path, exc)
        return None


def write_entry(path: Path, key: str, what: str = "cache", *, compress: bool = True, **arrays) -> bool:
    """Write a cache entry atomically; returns False (with a warning) on failure."""
    from .files import atomic_write

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        save = np.savez_compressed if compress else np.savez

        def write(tmp):
            with open(tmp, "wb") as fh:
                save(fh, key=np.array(key), **arrays)

        atomic_write(path, write, suffix=".npz", force=True)  # an entry for the same key is the same data
        return True
    except Exception as exc:  # the cache is an optimisation only
        logger.warning("could not write the %s %s (%s)", what, path, exc)
        return False
