"""A trained orad policy as files other frameworks load: ONNX (through jax2onnx) or plain NumPy arrays.

    orad export RUN --format onnx [--critic] [--seed S]    # RUN/export/policy.onnx (+ critic.onnx, obs_stats.json)
    orad export RUN --format npz                           # RUN/export/policy.npz

ONNX: one self-contained model per file, float32, batch dimension free.
- policy.onnx: input `observation` (B, obs_dim) in the environment's raw units, output `action` (B, act_dim).
  The dataset's observation normalisation is inside the graph. BCQ's policy samples latents; an ONNX file holds
  no random numbers, so its n latents are drawn once (from --seed) and shared by every state (`frozen_act`).
- critic.onnx (--critic): inputs `observation` (B, obs_dim) raw and `action` (B, act_dim), output `q` (B,): the
  first critic, Q1, the one orad's attacks target.
- obs_stats.json: the data's observation mean, std, min and max, what `orad attack --policy ... --obs-stats`
  needs to set the eps-ball (so the file loads back into orad with nothing else).
Every export is read back with orad's own ONNX loader and must reproduce orad's actions (and Q) within 1e-5 on
1,000 of the training data's observations, or nothing is written.

npz (every seed, documented in README "Exporting a policy"): `meta` (a JSON string: format version, algo, env,
seeds, algo_config, orad version), `obs_mean`, `obs_std`, `obs_min`, `obs_max` (obs_dim,), and one array per
network weight, `actor/<flax path>` and `critic/<flax path>`, each with a leading axis over the run's seeds
(Dense layers: `.../kernel` (S, in, out), `.../bias` (S, out); apply as x @ kernel + bias).
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from orad import __version__, fileio
from orad.errors import ConfigError, OradError
from orad.policy import Policy, load_policy

FORMATS = ("onnx", "npz")
NPZ_FORMAT_VERSION = 1
CHECK_ROWS = 1000
# jax2onnx writes opset 23 by default; orad's own ONNX runtime (jaxonnxruntime 0.3) implements its operators up
# to opset 13-18, as do most deployed runtimes: 17 is what PyTorch exports by default.
OPSET = 17
TOLERANCE = 1e-5


class ExportError(OradError):
    """An export that cannot be made, or whose file would not reproduce orad's policy."""


def export(run_dir: str | os.PathLike, fmt: str = "onnx", out: str | os.PathLike | None = None, critic: bool = False,
           seed: int | None = None) -> dict:
    """Export the policy of a finished run; returns what was written and how well it matches orad's own."""
    if fmt not in FORMATS:
        raise ConfigError(f"--format must be one of {', '.join(FORMATS)} (got {fmt!r})")
    policy = load_policy(run_dir)
    folder = Path(run_dir) / "export" if out is None else Path(out).expanduser()
    if fmt == "npz":
        if critic or seed is not None:
            raise ConfigError("--critic and --seed apply to --format onnx (an npz holds every seed and its critics)")
        return _export_npz(policy, folder)
    return _export_onnx(policy, folder, critic, seed, _check_observations(run_dir, policy))


# ---- ONNX ----------------------------------------------------------------------------------------------

def _export_onnx(policy: Policy, folder: Path, with_critic: bool, seed: int | None, probe: np.ndarray) -> dict:
    from orad import onnx_model  # (its import also silences JAX's int64 -> int32 warning for shape arithmetic)

    try:
        from jax2onnx import to_onnx
    except ImportError:
        raise ConfigError("orad export --format onnx needs jax2onnx: pip install 'orad[export]'") from None
    seed = policy.seeds[0] if seed is None else seed
    if seed not in policy.seeds:
        raise ConfigError(f"--seed {seed}: the run has seeds {list(policy.seeds)}")
    index = policy.seeds.index(seed)
    params = jax.tree.map(lambda x: x[index], policy.actor_params)
    # Only the first critic's slice of the twin ensemble goes into the file (q_value reads member 0 of it).
    critic_params = jax.tree.map(lambda x: np.asarray(x[index][:1]), policy.critic_params)
    mean, std = jnp.asarray(policy.obs_mean), jnp.asarray(policy.obs_std)
    algo, config, spec = policy.algo, policy.algo_config, policy.env
    frozen = None if algo.frozen_act is None else algo.frozen_act(config, jax.random.key(seed), spec.act_dim)

    def act(observation):
        normalized = (observation - mean) / std
        if frozen is not None:
            return frozen(params, normalized)
        return algo.act(config, params, normalized, None)

    def q1(observation, action):
        return algo.q_value(config, critic_params, (observation - mean) / std, action)

    folder.mkdir(parents=True, exist_ok=True)
    meta = {"orad_version": __version__, "algo": algo.name, "env": spec.gym_id, "seed": str(seed),
            "input": "raw observations (normalisation inside)",
            "latents": "frozen at export (drawn once from the seed)" if frozen is not None else "none"}
    written = {}
    policy_model = to_onnx(act, [("B", spec.obs_dim)], model_name=f"orad_{algo.name}_policy", opset=OPSET,
                           input_names=["observation"], output_names=["action"])
    critic_model = None if not with_critic else to_onnx(
        q1, [("B", spec.obs_dim), ("B", spec.act_dim)], model_name=f"orad_{algo.name}_q1", opset=OPSET,
        input_names=["observation", "action"], output_names=["q"])
    written["policy"] = _write_model(policy_model, folder / "policy.onnx", meta)
    if critic_model is not None:
        written["critic"] = _write_model(critic_model, folder / "critic.onnx", {**meta, "network": "Q1"})
    stats = {"mean": policy.obs_mean.tolist(), "std": policy.obs_std.tolist(), "min": policy.obs_min.tolist(),
             "max": policy.obs_max.tolist()}
    written["obs_stats"] = folder / "obs_stats.json"
    fileio.write_json(written["obs_stats"], stats)

    # Read back with orad's own ONNX loader (jaxonnxruntime): the file must act as orad does.
    loaded = onnx_model.load(written["policy"], (spec.obs_dim,), spec.act_dim, role="policy")
    actions = np.asarray(jax.jit(act)(probe))
    errors = {"policy": float(np.abs(np.asarray(loaded(probe)) - actions).max())}
    if with_critic:
        loaded_q = onnx_model.load(written["critic"], (spec.obs_dim, spec.act_dim), 1, role="critic")
        reference = np.asarray(q1(probe, actions))
        # Q is in return units (hundreds): its error is relative to max(1, |Q|), the actions' absolute
        errors["critic"] = float((np.abs(np.asarray(loaded_q(probe, actions)).reshape(-1) - reference)
                                  / np.maximum(1.0, np.abs(reference))).max())
    bad = {k: v for k, v in errors.items() if not v <= TOLERANCE}
    if bad:
        for path in written.values():
            path.unlink(missing_ok=True)
        raise ExportError(f"the exported {', '.join(bad)} differs from orad's by up to {max(bad.values()):.3g} "
                          f"(> {TOLERANCE}) on {len(probe)} observations; nothing written")
    return {"format": "onnx", "algo": algo.name, "env": spec.name, "seed": seed, "frozen_latents": frozen is not None,
            "files": {k: str(v) for k, v in written.items()}, "max_abs_error": errors, "checked_rows": len(probe)}


def _write_model(model, path: Path, meta: dict) -> Path:
    import onnx

    for key, value in meta.items():
        model.metadata_props.add(key=key, value=value)
    data = model.SerializeToString()
    onnx.checker.check_model(onnx.load_model_from_string(data))
    fileio.write_bytes(path, data)
    return path


def _check_observations(run_dir, policy: Policy) -> np.ndarray:
    """1,000 raw observations to compare the exported file with orad on: the training data's where it is still
    readable, else draws from the data's normal approximation (mean, std) inside its range."""
    from orad.data import load_dataset
    from orad.data.registry import BUILDERS, cached_path
    from orad.rundir import RunDir

    rng = np.random.default_rng(0)
    try:
        source = RunDir.at(run_dir).read_json(RunDir.at(run_dir).run_file)["identity"]["dataset"]["source"]
        readable = cached_path(source).is_file() if source in BUILDERS else Path(source).exists()  # never rebuild
        if readable:
            data, _ = load_dataset(source, env=policy.env.name, progress=False)
            rows = rng.choice(len(data.observations), min(CHECK_ROWS, len(data.observations)), replace=False)
            return data.observations[np.sort(rows)].astype(np.float32)
    except (OradError, KeyError, TypeError, OSError):
        pass
    draws = policy.obs_mean + policy.obs_std * rng.standard_normal((CHECK_ROWS, policy.env.obs_dim))
    return np.clip(draws, policy.obs_min, policy.obs_max).astype(np.float32)


# ---- npz -----------------------------------------------------------------------------------------------

def _flatten(prefix: str, tree) -> dict[str, np.ndarray]:
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)
        flat[f"{prefix}/{name}"] = np.asarray(leaf, np.float32)
    return flat


def _export_npz(policy: Policy, folder: Path) -> dict:
    meta = {"format_version": NPZ_FORMAT_VERSION, "orad_version": __version__, "algo": policy.algo.name,
            "env": policy.env.name, "gym_id": policy.env.gym_id, "seeds": list(policy.seeds),
            "algo_config": asdict(policy.algo_config), "obs_dim": policy.env.obs_dim, "act_dim": policy.env.act_dim}
    arrays = {"meta": np.asarray(json.dumps(meta)), "obs_mean": policy.obs_mean, "obs_std": policy.obs_std,
              "obs_min": policy.obs_min, "obs_max": policy.obs_max,
              **_flatten("actor", policy.actor_params), **_flatten("critic", policy.critic_params)}
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "policy.npz"
    with fileio.atomic_path(path) as tmp, open(tmp, "wb") as f:  # a file object: savez would append ".npz"
        np.savez(f, **arrays)
    return {"format": "npz", "algo": policy.algo.name, "env": policy.env.name, "seeds": list(policy.seeds),
            "files": {"weights": str(path)}, "arrays": len(arrays)}


def read_npz(path: str | os.PathLike) -> tuple[dict, dict[str, np.ndarray]]:
    """(meta, arrays) of an npz export: the documented layout, read with numpy only."""
    with np.load(Path(path).expanduser(), allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    return json.loads(str(arrays.pop("meta"))), arrays
