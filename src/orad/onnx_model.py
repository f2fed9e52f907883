"""ONNX models (policies and critics exported by other libraries) as JAX functions that PGD differentiates.

The file is parsed by the `onnx` package (protobuf: no code in a file can run, unlike a PyTorch pickle) and
executed by `jaxonnxruntime`'s operator implementations, so an imported network is an ordinary traceable JAX
function: jit, vmap and grad work through it. (Chosen after trying it against the pinned JAX 0.10: the
operators MLP policies use -- Gemm, MatMul, Add, Sub, Mul, Div, Relu, Tanh, Sigmoid, Clip, Concat, Reshape,
Flatten, Squeeze, Unsqueeze, Constant, Identity, Cast -- all run, and d3rlpy's and torch's exports match
onnxruntime within 1e-5; tests/test_external_policy.py.)

A model is traced once on a single row and then vmapped over rows: d3rlpy exports with the batch dimension
fixed at 1, torch exports usually leave it free, and one row at a time serves both with the same static shapes.
What `load` refuses, before any rollout: a file that is not ONNX, a PyTorch pickle (with how to export ONNX),
an operator jaxonnxruntime does not implement (naming the operator and the node), inputs or outputs whose
sizes differ from what the caller expects.
"""

from __future__ import annotations

import hashlib
import os
import warnings
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from orad.errors import OradError

EXPORT_HINT = ("export an ONNX file instead: d3rlpy: `algo.save_policy('policy.onnx')`; a torch module: "
               "`torch.onnx.export(module, example_input, 'policy.onnx', dynamo=False)`")
_PICKLE_SUFFIXES = (".pt", ".pth", ".d3", ".pkl", ".pickle", ".ckpt", ".bin")

# ONNX writes shapes and indices as int64; JAX (x64 off, as orad runs it) holds them as int32, which is exact
# for any shape an MLP has. The warning JAX prints for each such cast says nothing a user can act on.
warnings.filterwarnings("ignore", message="Explicitly requested dtype int64 requested", category=UserWarning)


class ModelFileError(OradError):
    """A model file orad cannot or will not run."""


class InputCountError(ModelFileError):
    """A model with another number of inputs than the caller's (a critic may take (s, a) or their concatenation)."""


@dataclass(frozen=True)
class OnnxFunction:
    """A loaded model: `fn(*inputs)` maps batches (B, d_i) to the first output, reshaped to (B, -1)."""

    path: Path
    sha256: str
    input_sizes: tuple[int, ...]  # feature size of each input (after the batch dimension)
    output_size: int
    fn: Callable[..., jnp.ndarray]

    def __call__(self, *inputs):
        return self.fn(*inputs)


def load(path: str | os.PathLike, input_sizes: tuple[int, ...], output_size: int | None = None,
         role: str = "policy") -> OnnxFunction:
    """The ONNX model at `path` as a JAX function of len(input_sizes) batched inputs, checked against the sizes
    the caller expects (`role` names the model in errors: "policy", "critic")."""
    import onnx

    path = Path(path).expanduser()
    if not path.is_file():
        raise ModelFileError(f"--{role} {path}: no such file")
    data = path.read_bytes()
    _refuse_pickles(path, data, role)
    try:
        model = onnx.load_model_from_string(data)
    except Exception as err:  # protobuf's DecodeError and friends: the file is not an ONNX model
        raise ModelFileError(f"--{role} {path}: not an ONNX model ({type(err).__name__}: {err})") from None
    if not model.graph.node or not model.graph.output:
        raise ModelFileError(f"--{role} {path}: not an ONNX model (no graph)")
    _refuse_unsupported_operators(path, model, role)
    initializers = {t.name for t in model.graph.initializer}
    inputs = [i for i in model.graph.input if i.name not in initializers]  # old exporters list weights as inputs
    if len(inputs) != len(input_sizes):
        raise InputCountError(f"--{role} {path}: the model takes {len(inputs)} input(s) "
                             f"({', '.join(i.name for i in inputs)}); a {role} here takes {len(input_sizes)}")
    for value, size in zip(inputs, input_sizes):
        dims = [d.dim_value if d.HasField("dim_value") else None for d in value.type.tensor_type.shape.dim]
        if len(dims) != 2 or dims[1] != size or dims[0] not in (None, 1):
            shown = "x".join("?" if d is None else str(d) for d in dims)
            raise ModelFileError(f"--{role} {path}: input {value.name!r} has shape [{shown}]; expected "
                                 f"[batch x {size}] (batch free or 1) for this environment")
    from jaxonnxruntime import call_onnx, config as jaxort_config

    # Shape inputs computed inside the graph (Shape -> Concat -> Reshape, as jax2onnx and torch's dynamic-batch
    # exports write them) are accepted: every call below traces the model on one row of fixed shape (1, d), so
    # the shapes the graph computes are the same on every call.
    jaxort_config.update("jaxort_only_allow_initializers_as_static_args", False)
    _repair_clip()

    examples = [np.zeros((1, size), np.float32) for size in input_sizes]
    try:
        model_fn, weights = call_onnx.call_onnx_model(model, examples)
        out = np.asarray(model_fn(weights, examples)[0])
    except Exception as err:  # a graph jaxonnxruntime cannot trace (shapes, attributes it does not support)
        raise ModelFileError(f"--{role} {path}: cannot run it in JAX ({type(err).__name__}: {err})") from None
    if out.shape[0] != 1 or (output_size is not None and int(np.prod(out.shape[1:])) != output_size):
        raise ModelFileError(f"--{role} {path}: output {model.graph.output[0].name!r} has shape {list(out.shape)} for "
                             f"one input row; expected [1 x {output_size}]")
    weights = jax.tree.map(jnp.asarray, weights)

    def one_row(*rows):
        return model_fn(weights, [row[None].astype(jnp.float32) for row in rows])[0].reshape(-1)

    def fn(*batches):
        return jax.vmap(one_row)(*batches)

    return OnnxFunction(path, hashlib.sha256(data).hexdigest(), tuple(input_sizes), int(np.prod(out.shape[1:])), fn)


def _repair_clip() -> None:
    """jaxonnxruntime 0.3.0 (the latest) runs ONNX Clip as jnp.clip(a_min=, a_max=), keywords JAX 0.10 removed:
    every model with a Clip (torch.clamp, BCQ's perturbation) would fail. Its handler looks the function up in
    its module at each call, so replacing it there repairs the operator with ONNX's semantics unchanged."""
    from jaxonnxruntime.onnx_ops import clip

    def onnx_clip(data, amin=None, amax=None):
        return data if amin is None and amax is None else jnp.clip(data, min=amin, max=amax)

    clip.onnx_clip = jax.jit(onnx_clip)


def _refuse_pickles(path: Path, data: bytes, role: str) -> None:
    """PyTorch and d3rlpy checkpoints are pickles (zip archives holding data.pkl, or raw pickle streams): loading
    one would run code from the file, so orad never does."""
    is_zip_pickle = False
    if data[:4] == b"PK\x03\x04":
        try:
            with zipfile.ZipFile(path) as archive:
                is_zip_pickle = any(n.endswith(".pkl") for n in archive.namelist())
        except zipfile.BadZipFile:
            pass
    if is_zip_pickle or data[:1] == b"\x80" or path.suffix.lower() in _PICKLE_SUFFIXES:
        raise ModelFileError(f"--{role} {path}: a PyTorch/pickle file; orad never unpickles (it could run code). "
                             + EXPORT_HINT)


def _refuse_unsupported_operators(path: Path, model, role: str) -> None:
    from jaxonnxruntime import call_onnx, config as jaxort_config

    # Shape inputs computed inside the graph (Shape -> Concat -> Reshape, as jax2onnx and torch's dynamic-batch
    # exports write them) are accepted: every call below traces the model on one row of fixed shape (1, d), so
    # the shapes the graph computes are the same on every call.
    jaxort_config.update("jaxort_only_allow_initializers_as_static_args", False)
    _repair_clip()

    handlers = call_onnx._get_all_handlers(model.opset_import)  # noqa: SLF001 (pinned version; no public list)
    for node in model.graph.node:
        if node.op_type not in handlers.get(node.domain, {}):
            raise ModelFileError(f"--{role} {path}: operator {node.op_type!r}"
                                 + (f" of domain {node.domain!r}" if node.domain else "")
                                 + f" (node {node.name or '(unnamed)'}) is not supported by orad's ONNX execution "
                                 "(jaxonnxruntime)")
