"""The training loop: many jitted updates per host call, seeds vmapped, checkpoints, metrics, resume.

The host loop runs `log_every` gradient steps per call of one compiled program: `lax.scan` over the
algorithm's pure `update`, `vmap`ped over a leading seed axis of the state (the dataset is shared, not copied
per seed). After each call it writes one metrics line per seed, checks for divergence, and every
`checkpoint_every` steps atomically saves the whole state. Running the same command again on the same
directory resumes from the last checkpoint, bit for bit as if it had never stopped.
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from orad import __version__, checkpoint, faults, fileio, jaxsetup, replay
from orad.algos import Algorithm, get_algorithm
from orad.data.dataset import Dataset
from orad.defenses import NO_DEFENSE, Defense, DefenseConfig, make_defense
from orad.data.registry import load_dataset
from orad.envs import get_env
from orad.errors import ConfigError, OradError
from orad.options import option
from orad.rundir import RunDir


@dataclass(frozen=True)
class TrainConfig:
    """One training run: which data, which algorithm, how long, which seeds."""

    dataset: str = option("hopper-medium-replay", "dataset name (see `orad data list`) or a .hdf5/.npz/Minari path")
    algo: str = option("td3bc", "offline RL algorithm: td3bc, cql or bcq")
    env: str = option("", "environment (hopper, halfcheetah, walker2d); empty: taken from the dataset")
    steps: int = option(500_000, "gradient steps per seed (the paper trains 500k)")
    seeds: tuple[int, ...] = option((0,), "seeds, trained side by side as one vmapped program")
    checkpoint_every: int = option(10_000, "gradient steps between checkpoints (a kill loses at most this many)")
    log_every: int = option(1_000, "gradient steps per compiled call; one metrics line per seed each time")
    algo_config: Any = option(None, "the algorithm's hyperparameters (None: its defaults)")
    defense: Any = option(None, "the defense, a DefenseConfig (None: no defense)")
    eval_every: int = option(0, "gradient steps between clean evaluations for the learning curve (0: none)")
    eval_episodes: int = option(5, "episodes per seed of each learning-curve evaluation")

    def resolved_algo_config(self, algo: Algorithm):
        return self.algo_config if self.algo_config is not None else algo.config_cls()

    @property
    def resolved_defense(self) -> DefenseConfig:
        return self.defense if self.defense is not None else DefenseConfig()


class DivergenceError(OradError):
    """Training produced NaN/inf or exploding values; the last good checkpoint is kept."""


@dataclass(frozen=True)
class TrainResult:
    run_dir: Path
    steps: int
    seeds: tuple[int, ...]
    wall_clock_s: float
    updates_per_s: float  # gradient steps per second summed over seeds
    final_metrics: list[dict]
    resumed_from: int | None  # step this invocation resumed from, if any


def validate(config: TrainConfig) -> tuple[Algorithm, Any]:
    algo = get_algorithm(config.algo)
    if not isinstance(config.resolved_defense, DefenseConfig):
        raise ConfigError(f"defense is a {type(config.defense).__name__}; it must be a DefenseConfig")
    config.resolved_defense.validate()
    if config.env:
        get_env(config.env)  # an unknown name fails here, before any data is loaded or built
    algo_config = config.resolved_algo_config(algo)
    if not isinstance(algo_config, algo.config_cls):
        raise ConfigError(f"algo_config is a {type(algo_config).__name__}; {algo.name} needs a {algo.config_cls.__name__}")
    per_update = algo.steps_per_update(algo_config)
    for name in ("steps", "checkpoint_every", "log_every"):
        value = getattr(config, name)
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be a positive integer (got {value!r})")
        if value % per_update:
            raise ConfigError(
                f"--{name.replace('_', '-')} must be a multiple of {per_update} ({algo.name} does {per_update} "
                f"gradient steps per update; got {value})"
            )
    for name in ("eval_every", "eval_episodes"):
        value = getattr(config, name)
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be a non-negative integer (got {value!r})")
    if config.eval_every and (config.eval_every % config.log_every or not config.eval_episodes):
        raise ConfigError(f"--eval-every ({config.eval_every}) must be a multiple of --log-every ({config.log_every}) "
                          f"and --eval-episodes positive")
    if config.checkpoint_every % config.log_every:
        raise ConfigError(
            f"--checkpoint-every ({config.checkpoint_every}) must be a multiple of --log-every ({config.log_every})"
        )
    seeds = config.seeds
    if not seeds or any(not isinstance(s, int) or s < 0 for s in seeds):
        raise ConfigError(f"--seeds must be non-negative integers (got {seeds!r})")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds has repeats ({seeds!r})")
    for field in dataclasses.fields(algo_config):
        value, flag = getattr(algo_config, field.name), "--" + field.name.replace("_", "-")
        if isinstance(value, bool):
            continue
        if isinstance(value, int) and value < 1:  # counts and sizes: batch, samples, frequencies
            raise ConfigError(f"{flag} must be a positive integer (got {value})")
        if isinstance(value, float) and not (np.isfinite(value) and value >= 0):
            raise ConfigError(f"{flag} must be a non-negative number (got {value})")
        if field.name in ("discount", "tau", "lmbda") and value > 1:
            raise ConfigError(f"{flag} must lie in [0, 1] (got {value})")
        if isinstance(value, tuple) and (not value or any(not isinstance(v, int) or v < 1 for v in value)):
            raise ConfigError(f"{flag} must be positive integers (got {','.join(map(str, value))})")
    return algo, algo_config


def dataset_fingerprint(dataset: Dataset) -> str:
    digest = hashlib.sha256()
    for array in (dataset.observations, dataset.actions, dataset.rewards, dataset.next_observations,
                  dataset.terminals, dataset.timeouts):
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


def to_transitions(dataset: Dataset, obs_mean: np.ndarray, obs_std: np.ndarray) -> replay.Transition:
    """The dataset on the device, normalized once (not per mini-batch)."""
    return replay.Transition(
        obs=jnp.asarray((dataset.observations - obs_mean) / obs_std),
        action=jnp.asarray(dataset.actions),
        reward=jnp.asarray(dataset.rewards),
        next_obs=jnp.asarray((dataset.next_observations - obs_mean) / obs_std),
        done=jnp.asarray(dataset.terminals, jnp.float32),
    )


def init_state(algo: Algorithm, algo_config, seeds, obs_dim: int, act_dim: int):
    keys = jnp.stack([jax.random.key(s) for s in seeds])
    return jax.vmap(lambda k: algo.init(algo_config, k, obs_dim, act_dim))(keys)


def make_train_chunk(algo: Algorithm, algo_config, defense: Defense = NO_DEFENSE):
    """jit(vmap over members(scan of `n_updates` updates)) -> (state, per-member metrics averaged over the chunk).

    A member is one seed's state (leading axis of `state`). `lams`, when given, is one defense weight per
    member: runs that differ only in lambda and seed then train as one program (the GPU path, where a wide
    vmap fills the device), with the numbers each would give alone."""

    def chunk(state, data, n_updates: int, lams=None):
        def one_member(member_state, lam):
            member_defense = defense if lam is None else defense._replace(lam=lam)

            def body(s, _):
                return algo.update(algo_config, s, data, member_defense)

            member_state, metrics = jax.lax.scan(body, member_state, None, length=n_updates)
            return member_state, jax.tree.map(lambda m: m.mean(axis=0), metrics)

        if lams is None:
            return jax.vmap(lambda s: one_member(s, None))(state)
        return jax.vmap(one_member)(state, lams)

    return jax.jit(chunk, static_argnums=2)


def _progress_bar(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="step", disable=None if enabled else True, dynamic_ncols=True,
                smoothing=0.1, desc="train")


def train(config: TrainConfig, out: str | Path, progress: bool = True, log=print) -> TrainResult:
    """Train (or resume, or just report a finished run) into directory `out`. See the module docstring."""
    algo, algo_config = validate(config)
    jaxsetup.configure()
    dataset, env_spec = load_dataset(config.dataset, config.env or None, log=log)
    obs_mean, obs_std = dataset.observation_stats()
    run = RunDir.at(out)
    defense_config = config.resolved_defense
    identity = {
        # the learning-curve evaluations do not change the trained numbers: not part of the run's identity
        "train": {**_without(_jsonable(config), "eval_every", "eval_episodes"), "algo_config": _jsonable(algo_config), "defense": _jsonable(defense_config)},
        "env": env_spec.name,
        "dataset": {"source": dataset.source, "transitions": dataset.size, "sha256": dataset_fingerprint(dataset)},
    }
    resuming = run.claim(identity)
    if run.finished:
        result = run.read_json(run.result_file)
        log(f"{run.path}: already finished ({result['steps']} steps); nothing to do")
        return _result_from_json(run, result, None)

    state = init_state(algo, algo_config, config.seeds, dataset.obs_dim, dataset.act_dim)
    step, elapsed, resumed_from = 0, 0.0, None
    if resuming and run.checkpoint_file.is_file():
        state, meta = checkpoint.load(run.checkpoint_file, state)
        step, elapsed, resumed_from = int(meta["step"]), float(meta["elapsed_s"]), int(meta["step"])
        run.truncate_metrics(step)
        log(f"resuming {run.path} from step {step}/{config.steps} (checkpoint)")
    else:
        run.truncate_metrics(0)
        log(f"training {algo.name} on {dataset.source} ({env_spec.gym_id}, {dataset.size} transitions), "
            f"seeds {list(config.seeds)}, {config.steps} steps -> {run.path}")

    data = to_transitions(dataset, obs_mean, obs_std)
    # The training attack keeps s~ inside the data's observation range, as the evaluation attacks do.
    lower = jnp.asarray((dataset.observations.min(axis=0) - obs_mean) / obs_std)
    upper = jnp.asarray((dataset.observations.max(axis=0) - obs_mean) / obs_std)
    defense = make_defense(defense_config, algo, algo_config, lower, upper)
    train_chunk = make_train_chunk(algo, algo_config, defense)
    per_update = algo.steps_per_update(algo_config)
    last_metrics: list[dict] = []

    checkpoint_step = step if resuming and run.checkpoint_file.is_file() else None

    def save_checkpoint(at_step: int, state_at_step) -> None:
        nonlocal checkpoint_step
        checkpoint.save(run.checkpoint_file, state_at_step, {"step": at_step, "elapsed_s": elapsed})
        checkpoint_step = at_step

    bar = _progress_bar(config.steps, step, progress)
    try:
        while step < config.steps:
            n = min(config.log_every, config.steps - step)
            started = time.perf_counter()
            new_state, metrics = train_chunk(state, data, n // per_update)
            metrics = jax.tree.map(np.asarray, jax.block_until_ready(metrics))
            seconds = time.perf_counter() - started
            if faults.diverges_by(step + n):
                metrics = {**metrics, "critic_loss": np.full_like(metrics["critic_loss"], np.nan)}
            _check_finite(metrics, step + n, config.seeds, run, checkpoint_step)
            state, step, elapsed = new_state, step + n, elapsed + seconds
            last_metrics = [
                {"step": step, "seed": seed, **{k: float(v[i]) for k, v in metrics.items()},
                 "steps_per_s": n / seconds, "wall_clock_s": elapsed}
                for i, seed in enumerate(config.seeds)
            ]
            if config.eval_every and (step % config.eval_every == 0 or step == config.steps):
                curve = curve_point(algo, algo_config, state, config, env_spec, dataset)
                for row, (ret, score) in zip(last_metrics, curve):
                    row.update(eval_return=ret, eval_normalized=score)
            run.append_metrics(last_metrics)
            if step % config.checkpoint_every == 0 or step == config.steps:
                save_checkpoint(step, state)
            bar.update(n)
            bar.set_postfix(critic=f"{last_metrics[0]['critic_loss']:.3g}", q=f"{last_metrics[0]['q_mean']:.3g}",
                            upd_s=f"{n * len(config.seeds) / seconds:.0f}")
    except KeyboardInterrupt:
        save_checkpoint(step, state)  # the last completed chunk: a Ctrl-C loses nothing
        bar.close()
        raise
    bar.close()

    save_policy(run, algo, algo_config, state, config.seeds, env_spec.name, dataset, defense_config)
    result = {
        "steps": step,
        "seeds": list(config.seeds),
        "wall_clock_s": elapsed,
        "updates_per_s": step * len(config.seeds) / elapsed if elapsed else 0.0,
        "final_metrics": last_metrics,
        "orad_version": __version__,
    }
    fileio.write_json(run.result_file, result)
    log(f"finished: {step} steps x {len(config.seeds)} seed(s) in {elapsed:.1f} s "
        f"({result['updates_per_s']:.0f} updates/s); policy in {run.policy_file}")
    return _result_from_json(run, result, resumed_from)


def curve_point(algo: Algorithm, algo_config, state, config: TrainConfig, env_spec, dataset: Dataset):
    """(mean return, mean normalized score) per seed of the networks as they are now: a clean evaluation of
    `eval_episodes` episodes from the fixed evaluation seeds, so the points of a learning curve compare."""
    from orad.evaluation import evaluate
    from orad.policy import Policy

    obs_mean, obs_std = dataset.observation_stats()
    policy = Policy(algo, algo_config, env_spec, tuple(config.seeds), algo.actor_params(state),
                    algo.critic_params(state), obs_mean, obs_std, dataset.observations.min(axis=0),
                    dataset.observations.max(axis=0))
    result = evaluate(policy, episodes=config.eval_episodes)
    return [(float(r.mean()), float(n.mean())) for r, n in zip(result.returns, result.normalized)]


def save_policy(run: RunDir, algo: Algorithm, algo_config, state, seeds, env: str, dataset: Dataset,
                defense: DefenseConfig | None = None) -> None:
    """The trained actors and critics of all seeds with the data's observation statistics: the normalization
    the policy needs, and the observation range attacks may clip perturbed observations to."""
    obs_mean, obs_std = dataset.observation_stats()
    meta = {
        "algo": algo.name,
        "algo_config": _jsonable(algo_config),
        "defense": _jsonable(defense or DefenseConfig()),
        "env": env,
        "seeds": list(seeds),
        "obs_mean": obs_mean.tolist(),
        "obs_std": obs_std.tolist(),
        "obs_min": dataset.observations.min(axis=0).tolist(),
        "obs_max": dataset.observations.max(axis=0).tolist(),
    }
    params = {"actor": algo.actor_params(state), "critic": algo.critic_params(state)}
    checkpoint.save(run.policy_file, params, meta)


def _check_finite(metrics: dict, step: int, seeds, run: RunDir, checkpoint_step: int | None) -> None:
    for name, values in metrics.items():
        bad = ~np.isfinite(values) | (np.abs(values) > 1e8)
        if bad.any():
            seed = seeds[int(np.flatnonzero(bad)[0])]
            kept = f"the last good checkpoint (step {checkpoint_step}) is kept in {run.checkpoint_file}" \
                if checkpoint_step is not None else "no checkpoint had been written yet"
            raise DivergenceError(
                f"training diverged: {name} = {float(values[bad][0])} for seed {seed} by step {step}; stopped, "
                f"{kept}. Lower the learning rates or lambda, or check the dataset's reward scale"
            )


def _without(mapping: dict, *keys: str) -> dict:
    return {k: v for k, v in mapping.items() if k not in keys}


def _jsonable(obj) -> dict:
    if dataclasses.is_dataclass(obj):
        out = {}
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                continue  # nested configs are recorded separately
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out
    raise TypeError(f"not a dataclass: {obj!r}")


def _result_from_json(run: RunDir, result: dict, resumed_from) -> TrainResult:
    return TrainResult(
        run_dir=run.path,
        steps=int(result["steps"]),
        seeds=tuple(result["seeds"]),
        wall_clock_s=float(result["wall_clock_s"]),
        updates_per_s=float(result["updates_per_s"]),
        final_metrics=list(result["final_metrics"]),
        resumed_from=resumed_from,
    )
