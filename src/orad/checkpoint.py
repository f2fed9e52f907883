"""Checkpoints of pytrees in flax's msgpack format: no pickle, nothing executable, written atomically.

A checkpoint file holds {"meta": plain JSON-like values, "state": the pytree's state dict}. Typed PRNG keys
are stored as their raw uint32 key data and re-wrapped on restore, guided by a template pytree of the same
structure (the freshly initialized state), which also checks that the file fits the run it is loaded into.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from orad import fileio
from orad.errors import RunDirError


def _is_key(x) -> bool:
    return isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _storable(tree: Any) -> Any:
    return jax.tree.map(lambda x: np.asarray(jax.random.key_data(x) if _is_key(x) else x), tree)


def to_bytes(tree: Any, meta: dict | None = None) -> bytes:
    payload = {"meta": meta or {}, "state": serialization.to_state_dict(_storable(tree))}
    return serialization.msgpack_serialize(payload)


def from_bytes(data: bytes, template: Any, source: str = "<bytes>") -> tuple[Any, dict]:
    try:
        payload = serialization.msgpack_restore(data)
        restored = serialization.from_state_dict(_storable(template), payload["state"])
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
