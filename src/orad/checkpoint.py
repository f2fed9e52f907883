"""Checkpoints of pytrees in flax's msgpack format: no pickle, nothing executable, written atomically, checksummed.

A checkpoint file holds {"meta": plain JSON-like values, "state": the pytree's state dict} as msgpack, then a
40-byte trailer: b"ORADSUM1" and the SHA-256 of the msgpack bytes before it. Loading verifies the trailer, so
a file damaged on disk or on a shared file system (one flipped byte) is refused naming the file, never read as
a slightly different network. Files written before checksums (no trailer: the committed zoo, whose manifest
holds their SHA-256, and run directories of orad <= 0.3) are read as they are. Typed PRNG keys are stored as
their raw uint32 key data and re-wrapped on restore, guided by a template pytree of the same structure (the
freshly initialized state), which also checks that the file fits the run it is loaded into.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from orad import fileio
from orad.errors import RunDirError

MAGIC = b"ORADSUM1"
FORMAT = 2  # in the payload of every checksummed file: one whose trailer was cut off is not taken for an old one
TRAILER = len(MAGIC) + 32


class ChecksumError(RunDirError):
    """A checkpoint whose bytes are not the ones written (damaged on disk, or cut short)."""


def _is_key(x) -> bool:
    return isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _storable(tree: Any) -> Any:
    return jax.tree.map(lambda x: np.asarray(jax.random.key_data(x) if _is_key(x) else x), tree)


def to_bytes(tree: Any, meta: dict | None = None) -> bytes:
    payload = {"meta": meta or {}, "state": serialization.to_state_dict(_storable(tree)), "format": FORMAT}
    body = serialization.msgpack_serialize(payload)
    return body + MAGIC + hashlib.sha256(body).digest()


def _restore(data: bytes, source: str) -> dict:
    """The payload of a checkpoint file, its checksum verified. A file without one is read only if it is of the
    format before checksums (its payload says so)."""
    checked = len(data) >= TRAILER and data[-TRAILER:-32] == MAGIC
    body = data[:-TRAILER] if checked else data
    if checked and hashlib.sha256(body).digest() != data[-32:]:
        raise ChecksumError(f"{source}: damaged: its SHA-256 checksum does not match its contents (a changed or "
                            "lost byte on disk); it is not used")
    if not checked and MAGIC in data[-4 * TRAILER:]:  # a trailer that does not sit at the end
        raise ChecksumError(f"{source}: damaged: bytes were added or cut off after its checksum; it is not used")
    payload = serialization.msgpack_restore(body)
    if not checked and isinstance(payload, dict) and payload.get("format", 1) >= FORMAT:
        raise ChecksumError(f"{source}: damaged: its checksum was cut off; it is not used")
    return payload


def read_meta(path: str | os.PathLike) -> dict:
    """The "meta" of a checkpoint file (its checksum verified), without restoring any arrays into a template."""
    path = Path(path)
    try:
        return dict(_restore(path.read_bytes(), str(path)).get("meta", {}))
    except ChecksumError:
        raise
    except Exception as err:  # msgpack's errors for a foreign or truncated file
        raise RunDirError(f"{path}: not an orad checkpoint ({type(err).__name__}: {err})") from None


def from_bytes(data: bytes, template: Any, source: str = "<bytes>") -> tuple[Any, dict]:
    try:
        payload = _restore(data, source)
        restored = serialization.from_state_dict(_storable(template), payload["state"])
    except ChecksumError:
        raise
    except Exception as err:  # msgpack/flax raise many types for damaged or foreign files
        raise RunDirError(f"{source}: not a checkpoint of this run ({type(err).__name__}: {err})") from None

    def back(t, r):
        r = np.asarray(r)
        if _is_key(t):
            if r.shape != jax.random.key_data(t).shape:
                raise RunDirError(f"{source}: a PRNG key of shape {r.shape} does not fit this run")
            return jax.random.wrap_key_data(jnp.asarray(r, jnp.uint32), impl=jax.random.key_impl(t))
        if r.shape != np.shape(t):
            raise RunDirError(f"{source}: an array of shape {r.shape} where this run has {np.shape(t)}")
        return jnp.asarray(r, dtype=jnp.asarray(t).dtype)

    return jax.tree.map(back, template, restored), dict(payload.get("meta", {}))


def save(path: str | os.PathLike, tree: Any, meta: dict | None = None) -> None:
    fileio.write_bytes(path, to_bytes(tree, meta))


def load(path: str | os.PathLike, template: Any) -> tuple[Any, dict]:
    path = Path(path)
    return from_bytes(path.read_bytes(), template, str(path))
