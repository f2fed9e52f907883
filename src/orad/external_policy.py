"""Policies trained outside orad, as orad `Policy`s, so every attack, eps sweep, table and JSON works on them.

Three kinds, by what orad can do with them:
    ONNX file        d3rlpy's `save_policy("policy.onnx")`, `torch.onnx.export(...)`: run in JAX
                     (orad.onnx_model), so PGD differentiates through it: every attack
    JAX function     act(obs) -> action (and q(obs, action) -> Q), differentiable: every attack
    numpy callable   a black box (e.g. a torch module's forward): numpy in, numpy out, called from JAX as a host
                     callback; the attacks that need no gradient only (random, the sampling attacks)
With a critic, the attacks that query the policy's own Q (`Attack.needs_critic`) run too; without one,
they are refused naming what is missing. Q_R (robust critic) is fitted by orad on the policy's own rollouts,
so it needs nothing but the policy.

The eps-ball is defined by observation statistics (mean/std: the ball's units; min/max: the range clip): a
dataset's (as for orad's own runs; `orad.load_dataset` names or files) or a JSON file {"mean": [...], "std":
[...], optional "min"/"max"}. `policy_input` says what the model itself takes: "raw" observations (d3rlpy's
export has its observation scaler inside) or observations "normalized" with those same statistics (a CORL actor,
which normalizes outside the network and saves no statistics).

Every policy is probed on observations before any rollout: the output sizes must match the environment and be
finite, and a fingerprint of its outputs (`policy_identity`) keys the folder where Q_R is cached, so another
policy is never attacked with a stale Q_R.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from orad.algos.common import Algorithm
from orad.envs import EnvSpec, get_env
from orad.errors import ConfigError, OradError, PolicyError
from orad.policy import Policy

POLICY_INPUTS = ("raw", "normalized")
PROBE_ROWS = 1000


class ExternalPolicyError(PolicyError):
    """An imported policy that does not fit the environment or misbehaves on the probe."""


@dataclass(frozen=True)
class ObservationStats:
    mean: np.ndarray
    std: np.ndarray
    low: np.ndarray  # the range clip's bounds, raw units (-inf/inf: no clip)
    high: np.ndarray
    probe: np.ndarray  # raw observations the policy is probed on (the dataset's, or drawn around the mean)
    source: str


def observation_stats(env: EnvSpec, dataset: str | None = None, stats_file: str | os.PathLike | None = None,
                      ) -> ObservationStats:
    """The ball's statistics from a dataset (name or file) or a JSON file, checked against `env`."""
    if (dataset is None) == (stats_file is None):
        raise ConfigError("give the observation statistics that define the eps-ball: --dataset NAME_OR_PATH or "
                          "--obs-stats FILE.json (one of them)")
    if dataset is not None:
        from orad.data import load_dataset

        data, _ = load_dataset(dataset, env=env.name)
        if data.obs_dim != env.obs_dim:
            raise ConfigError(f"--dataset {dataset}: observations of size {data.obs_dim}, {env.gym_id} has {env.obs_dim}")
        mean, std = data.observation_stats()
        rows = np.random.default_rng(0).choice(len(data.observations), min(PROBE_ROWS, len(data.observations)),
                                               replace=False)
        return ObservationStats(mean, std, data.observations.min(0).astype(np.float32),
                                data.observations.max(0).astype(np.float32),
                                data.observations[np.sort(rows)].astype(np.float32), f"dataset {dataset}")
    path = Path(stats_file).expanduser()
    try:
        raw = json.loads(path.read_text())
        mean, std = (np.asarray(raw[k], np.float32) for k in ("mean", "std"))
        low = np.asarray(raw.get("min", [-np.inf] * env.obs_dim), np.float32)
        high = np.asarray(raw.get("max", [np.inf] * env.obs_dim), np.float32)
    except FileNotFoundError:
        raise ConfigError(f"--obs-stats {path}: no such file") from None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ConfigError(f"--obs-stats {path}: expected JSON {{\"mean\": [...], \"std\": [...]}} ({err})") from None
    for name, value in (("mean", mean), ("std", std), ("min", low), ("max", high)):
        if value.shape != (env.obs_dim,):
            raise ConfigError(f"--obs-stats {path}: {name} has {value.size} values, {env.gym_id} observations have "
                              f"{env.obs_dim}")
    if not (np.isfinite(mean).all() and np.isfinite(std).all() and (std > 0).all()):
        raise ConfigError(f"--obs-stats {path}: mean must be finite and std finite and positive")
    probe = mean + std * np.random.default_rng(0).standard_normal((PROBE_ROWS, env.obs_dim)).astype(np.float32)
    return ObservationStats(mean, std, low, high, probe.astype(np.float32), f"obs-stats {path}")


def from_functions(act: Callable, env: str | EnvSpec, stats: ObservationStats, q: Callable | None = None, *,
                   policy_input: str = "raw", black_box: bool = False, title: str = "external") -> Policy:
    """A Policy of `act(obs (B, o)) -> action (B, a)` and optionally `q(obs, action) -> Q (B,) or (B, 1)`, on the
    observations `policy_input` names. JAX-traceable functions get every attack; `black_box=True` marks numpy
    callables (called through jax.pure_callback; gradient-free attacks only)."""
    spec = get_env(env) if isinstance(env, str) else env
    if policy_input not in POLICY_INPUTS:
        raise ConfigError(f"--policy-input must be raw or normalized (got {policy_input!r})")
    mean, std = jnp.asarray(stats.mean), jnp.asarray(stats.std)
    to_input = (lambda obs_norm: obs_norm * std + mean) if policy_input == "raw" else (lambda obs_norm: obs_norm)
    _probe(act, q, spec, stats, policy_input, black_box, title)
    if black_box:
        act, q = _host_callback(act, spec.act_dim), (None if q is None else _host_callback(q, 1))
    actor = lambda obs_norm: act(to_input(obs_norm)).reshape(*obs_norm.shape[:-1], spec.act_dim)  # noqa: E731
    q_value = None if q is None else (
        lambda config, params, obs_norm, action: q(to_input(obs_norm), action).reshape(obs_norm.shape[:-1]))
    algo = Algorithm(
        name="external", title=title, summary="a policy trained outside orad (attack only)", config_cls=type(None),
        init=_not_trainable, update=_not_trainable, act=lambda config, params, obs, key=None: actor(obs),
        deterministic_action=lambda config, params, obs: actor(obs), actor_params=_not_trainable,
        critic_params=_not_trainable, q_value=q_value, steps_per_update=_not_trainable,
        differentiable=not black_box)
    placeholder = jnp.zeros((1, 1), jnp.float32)  # one "seed"; the networks' weights live in the functions
    return Policy(algo, None, spec, (0,), placeholder, placeholder, stats.mean.astype(np.float32),
                  stats.std.astype(np.float32), stats.low, stats.high)


def from_onnx(policy_file: str | os.PathLike, env: str | EnvSpec, stats: ObservationStats,
              critic_file: str | os.PathLike | None = None, policy_input: str = "raw") -> Policy:
    """A Policy of an ONNX actor (one input: observations) and optionally an ONNX critic (inputs: observations and
    action, or one concatenated input), both on the observations `policy_input` names."""
    from orad import onnx_model

    spec = get_env(env) if isinstance(env, str) else env
    actor = onnx_model.load(policy_file, (spec.obs_dim,), spec.act_dim, role="policy")
    q = None
    if critic_file is not None:
        try:
            critic = onnx_model.load(critic_file, (spec.obs_dim, spec.act_dim), 1, role="critic")
            q = critic.fn
        except onnx_model.InputCountError:  # one input: observation and action concatenated
            joined = onnx_model.load(critic_file, (spec.obs_dim + spec.act_dim,), 1, role="critic")
            q = lambda obs, action: joined.fn(jnp.concatenate([obs, action], -1))  # noqa: E731
    return from_functions(actor.fn, spec, stats, q, policy_input=policy_input, title=Path(policy_file).name)


def policy_identity(policy: Policy, stats: ObservationStats) -> str:
    """A fingerprint of what the policy does: its actions (and Q) on the probe observations, with the ball's
    statistics. Two policies with the same identity get the same attacks."""
    obs_norm = jnp.asarray((stats.probe[:64] - stats.mean) / stats.std)
    actions = np.asarray(policy.deterministic_action(None, obs_norm), np.float32)
    digest = hashlib.sha256(np.round(actions, 5).tobytes())
    if policy.algo.q_value is not None:
        digest.update(np.round(np.asarray(policy.q_value(None, obs_norm, jnp.asarray(actions))), 3).tobytes())
    for array in (stats.mean, stats.std, stats.low, stats.high):
        digest.update(np.asarray(array, np.float32).tobytes())
    return digest.hexdigest()[:16]


def claim_work_dir(work_dir: str | os.PathLike, identity: str, description: dict) -> Path:
    """The folder where this policy's Q_R and reports live; refused if it holds another policy's."""
    path = Path(work_dir).expanduser()
    path.mkdir(parents=True, exist_ok=True)
    marker = path / "policy_identity.json"
    if marker.is_file():
        held = json.loads(marker.read_text()).get("identity")
        if held != identity:
            raise ConfigError(f"--out {path} holds the attacks of another policy (identity {held}, this one "
                              f"{identity}); give another --out")
    else:
        from orad import fileio

        fileio.write_json(marker, {"identity": identity, **description})
    return path


def _probe(act, q, spec: EnvSpec, stats: ObservationStats, policy_input: str, black_box: bool, title: str) -> None:
    """The model on the probe observations: output sizes and finiteness, before any rollout."""
    obs = stats.probe if policy_input == "raw" else (stats.probe - stats.mean) / stats.std
    obs = obs.astype(np.float32)
    try:
        actions = np.asarray(act(obs if black_box else jnp.asarray(obs)))
    except OradError:
        raise
    except Exception as err:
        raise ExternalPolicyError(f"{title}: the policy failed on a batch of {len(obs)} observations of size "
                                  f"{spec.obs_dim} ({type(err).__name__}: {err})") from None
    if actions.shape != (len(obs), spec.act_dim):
        raise ExternalPolicyError(f"{title}: the policy returned shape {list(actions.shape)} for {len(obs)} "
                                  f"observations; {spec.gym_id} needs [{len(obs)} x {spec.act_dim}]")
    if not np.isfinite(actions).all():
        bad = int((~np.isfinite(actions)).any(-1).sum())
        raise ExternalPolicyError(f"{title}: the policy's actions are NaN or infinite on {bad} of {len(obs)} "
                                  f"probe observations ({stats.source})")
    if q is not None:
        try:
            values = np.asarray(q(*((obs, actions) if black_box else (jnp.asarray(obs), jnp.asarray(actions)))))
        except Exception as err:
            raise ExternalPolicyError(f"{title}: the critic failed on (observation, action) batches "
                                      f"({type(err).__name__}: {err})") from None
        if values.size != len(obs):
            raise ExternalPolicyError(f"{title}: the critic returned shape {list(values.shape)} for {len(obs)} "
                                      "pairs; expected one Q value per pair")
        if not np.isfinite(values).all():
            raise ExternalPolicyError(f"{title}: the critic's Q values are NaN or infinite on the probe")


def _host_callback(fn: Callable, out_size: int) -> Callable:
    """A numpy function of (B, d) arrays, callable from traced JAX code (no gradient)."""
    def host(*arrays):
        lead = arrays[0].shape[:-1]
        flat = [np.asarray(a, np.float32).reshape(-1, a.shape[-1]) for a in arrays]
        return np.asarray(fn(*flat), np.float32).reshape(*lead, out_size)

    def call(*arrays):
        shape = jax.ShapeDtypeStruct((*arrays[0].shape[:-1], out_size), jnp.float32)
        return jax.pure_callback(host, shape, *arrays, vmap_method="broadcast_all")

    return call


def _not_trainable(*_args, **_kwargs):
    raise ConfigError("an imported policy can be attacked and evaluated, not trained by orad")
