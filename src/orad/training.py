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
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from orad import __version__, checkpoint, faults, fileio, jaxsetup, machine, replay
from orad.algos import ALGORITHMS, Algorithm, get_algorithm
from orad.data.dataset import Dataset
from orad.defenses import CONVENTIONS, NO_DEFENSE, Defense, DefenseConfig, make_defense, upgrade_legacy
from orad.data.registry import load_dataset
from orad.envs import get_env
from orad.errors import ConfigError, OradError, RunDirError
from orad.options import option
from orad.rundir import RunDir
from orad.tracking import TrackingConfig, open_trackers


@dataclass(frozen=True)
class TrainConfig:
    """One training run: which data, which algorithm, how long, which seeds."""

    dataset: str = option("hopper-medium-replay", "dataset name (see `orad data list`) or a .hdf5/.npz/Minari path")
    algo: str = option("td3bc", f"offline RL algorithm: {', '.join(ALGORITHMS)}")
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
    wall_clock_s: float  # the training loop's time, anything that stopped the process included
    updates_per_s: float  # steady-state gradient steps per second summed over seeds (see _steady_rate)
    final_metrics: list[dict]
    resumed_from: int | None  # step this invocation resumed from, if any
    machine: str | None = None  # where it trained (orad.machine.describe); None for runs finished before 2026-12-18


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
    algo_config.validate()  # each algorithm's config checks its own fields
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


def train(config: TrainConfig, out: str | Path, progress: bool = True, log=print,
          tracking: TrackingConfig | None = None, config_format: str = "toml",
          finished_on_other_build: bool = False) -> TrainResult:
    """Train (or resume, or just report a finished run) into directory `out`. See the module docstring.
    `tracking` also sends the metrics to TensorBoard, W&B or CSV files (orad.tracking); the run's resolved
    config is written as RUN/config.toml (or .yaml: `config_format`), what `orad train --config` reads.
    `finished_on_other_build`: a finished run whose data was another build of the same named dataset (another
    machine's: the builder's bytes depend on the CPU type) is reported as finished, not refused; its run.json
    keeps the fingerprint of the data it trained on. A sweep sets it for run directories carried between
    machines."""
    algo, algo_config = validate(config)
    if tracking is not None:
        tracking.validate()  # a missing package is an error now, not after the dataset is built
    jaxsetup.configure()
    dataset, env_spec = load_dataset(config.dataset, config.env or None, log=log)
    algo_config = algo.resolved(algo_config, dataset, config.steps)
    run = RunDir.at(out)
    defense_config = config.resolved_defense
    identity = _identity(config, algo_config, env_spec, dataset)
    if finished_on_other_build and run.finished and _same_run_on_other_build(run, identity, config.dataset):
        result = run.read_json(run.result_file)
        log(f"{run.path}: already finished ({result['steps']} steps) on another build of {config.dataset}")
        return _result_from_json(run, result, None)
    resuming = run.claim(identity, upgrade=_upgrade_identity)
    _write_config(run, config, algo_config, tracking, config_format)
    if run.finished:
        result = run.read_json(run.result_file)
        log(f"{run.path}: already finished ({result['steps']} steps); nothing to do")
        return _result_from_json(run, result, None)

    state = init_state(algo, algo_config, config.seeds, dataset.obs_dim, dataset.act_dim)
    started = (f"training {algo.name} on {dataset.source} ({env_spec.gym_id}, {dataset.size} transitions), "
               f"seeds {list(config.seeds)}, {config.steps} steps -> {run.path}")
    trackers = (lambda step: open_trackers(tracking, run.path, config.seeds, step, identity)) if tracking else None
    fit = _fit(run, resuming, state, config, config.seeds, algo, algo_config, defense_config, None, env_spec, dataset,
               progress, log, started, trackers)
    save_policy(run, algo, algo_config, fit.state, config.seeds, env_spec, dataset, defense_config)
    result = _write_result(run, fit.step, config.seeds, fit.elapsed, fit.last_metrics)
    log(f"finished: {fit.step} steps x {len(config.seeds)} seed(s) in {fit.elapsed:.1f} s "
        f"({result['updates_per_s']:.0f} updates/s); policy in {run.policy_file}")
    return _result_from_json(run, result, fit.resumed_from)


def train_vmapped(configs: list[TrainConfig], outs: list[str | Path], group_root: str | Path,
                  progress: bool = False, log=print, tracking: TrackingConfig | None = None) -> list[TrainResult]:
    """Runs that differ only in their seed and defense weight, trained as ONE vmapped program: the GPU path,
    where a grid's seeds x lambdas fill the device as a few wide programs instead of many narrow ones.

    Each `configs[i]` has one seed; `outs[i]` ends exactly as `train(configs[i], outs[i])` would leave it (same
    identity, policy, metrics and result files), so evaluating it, resuming it or calling `train` on it again
    is unchanged. Its numbers are those of the separate run up to the float rounding of a wider program.
    While training, the group's checkpoints and metrics live in `group_root/<hash of the members>/` (running
    the same call again resumes there); it is removed once every member's directory is written.
    """
    if not configs or len(configs) != len(outs):
        raise ConfigError("train_vmapped needs one output directory per config, and at least one config")
    checked = [validate(c) for c in configs]
    if tracking is not None:
        tracking.validate()
    algo, algo_config = checked[0]
    shared = {_without_member(c, a) for c, (_, a) in zip(configs, checked)}
    if len(shared) > 1 or any(len(c.seeds) != 1 for c in configs):
        raise ConfigError("train_vmapped: the configs must differ only in their (single) seed and defense lambda")
    base = configs[0]
    jaxsetup.configure()
    dataset, env_spec = load_dataset(base.dataset, base.env or None, log=log)
    algo_config = algo.resolved(algo_config, dataset, base.steps)
    runs = [RunDir.at(o) for o in outs]
    identities = [_identity(c, algo_config, env_spec, dataset) for c in configs]
    for run, identity, config in zip(runs, identities, configs):
        run.claim(identity, upgrade=_upgrade_identity)
        _write_config(run, config, algo_config, tracking, "toml")
    todo = [i for i, run in enumerate(runs) if not run.finished]
    if todo:
        digest = hashlib.sha256(json.dumps([identities[i] for i in todo], sort_keys=True).encode()).hexdigest()
        group = RunDir.at(Path(group_root) / digest[:16])
        resuming = group.claim({"members": [identities[i] for i in todo]})
        seeds = tuple(configs[i].seeds[0] for i in todo)
        lams = jnp.asarray([configs[i].resolved_defense.lam for i in todo], jnp.float32)
        state = init_state(algo, algo_config, seeds, dataset.obs_dim, dataset.act_dim)
        started = (f"training {len(todo)} {algo.name} runs on {dataset.source} as one vmapped program "
                   f"(seeds {list(seeds)}, lambdas {[float(x) for x in lams]}), {base.steps} steps -> {group.path}")
        def trackers(step):  # each member's records go to its own run directory's trackers
            return _MemberTrackers([open_trackers(tracking, runs[i].path, configs[i].seeds, step, identities[i])
                                    for i in todo])

        fit = _fit(group, resuming, state, base, seeds, algo, algo_config, base.resolved_defense, lams, env_spec,
                   dataset, progress, log, started, trackers if tracking else None)
        rows = group.read_metrics()
        for member, i in enumerate(todo):  # result.json last: a member is finished only when all its files are
            run, config = runs[i], configs[i]
            run.truncate_metrics(0)
            run.append_metrics([_without(r, "member", "lam") for r in rows if r["member"] == member])
            member_state = jax.tree.map(lambda x: x[member:member + 1], fit.state)
            save_policy(run, algo, algo_config, member_state, config.seeds, env_spec, dataset,
                        config.resolved_defense)
            checkpoint.save(run.checkpoint_file, member_state, {"step": fit.step, "elapsed_s": fit.elapsed})
            _write_result(run, fit.step, config.seeds, fit.elapsed,
                          [_without(r, "member", "lam") for r in fit.last_metrics if r["member"] == member])
        shutil.rmtree(group.path, ignore_errors=True)
        log(f"finished: {len(todo)} runs x {fit.step} steps in {fit.elapsed:.1f} s "
            f"({fit.step * len(todo) / max(fit.elapsed, 1e-9):.0f} updates/s in total)")
    return [_result_from_json(run, run.read_json(run.result_file), None) for run in runs]


@dataclass
class _Fit:
    state: Any
    step: int
    elapsed: float
    last_metrics: list[dict]
    resumed_from: int | None


def _fit(run: RunDir, resuming: bool, state, config: TrainConfig, seeds, algo: Algorithm, algo_config,
         defense_config: DefenseConfig, lams, env_spec, dataset: Dataset, progress: bool, log, started: str,
         open_tracking=None) -> _Fit:
    """The host loop shared by `train` and `train_vmapped`: compiled chunks of updates, one metrics line per
    member and chunk, divergence checks, learning-curve points and checkpoints in `run`. `lams` (one defense
    weight per member) is None when every member uses `defense_config.lam`. `open_tracking(start_step)` opens
    the trackers every metrics line also goes to (None: none)."""
    step, elapsed, resumed_from = 0, 0.0, None
    restored = _restore_checkpoint(run, state, log) if resuming else None
    if restored is not None:
        state, meta, source = restored
        step, elapsed, resumed_from = int(meta["step"]), float(meta["elapsed_s"]), int(meta["step"])
        run.truncate_metrics(step)
        log(f"resuming {run.path} from step {step}/{config.steps} ({source})")
    else:
        run.truncate_metrics(0)
        log(started)

    obs_mean, obs_std = dataset.observation_stats()
    data = to_transitions(dataset, obs_mean, obs_std)
    # The training attack keeps s~ inside the data's observation range, as the evaluation attacks do.
    lower = jnp.asarray((dataset.observations.min(axis=0) - obs_mean) / obs_std)
    upper = jnp.asarray((dataset.observations.max(axis=0) - obs_mean) / obs_std)
    defense = make_defense(defense_config, algo, algo_config, lower, upper)
    train_chunk = make_train_chunk(algo, algo_config, defense)
    per_update = algo.steps_per_update(algo_config)
    member_seeds = tuple(seeds)

    def member_tags(i: int) -> dict:  # which member a metrics line is, when members differ in more than seed
        return {} if lams is None else {"member": i, "lam": float(lams[i])}

    # How an error names a member: its seed, and its lambda when members may share a seed.
    member_names = [f"seed {seed}" if lams is None else f"member {i} (seed {seed}, lambda {float(lams[i]):g})"
                    for i, seed in enumerate(member_seeds)]

    last_metrics: list[dict] = []
    checkpoint_step = step if restored is not None else None

    def save_checkpoint(at_step: int, state_at_step) -> None:
        nonlocal checkpoint_step
        if run.checkpoint_file.is_file():  # the last one becomes the previous one (a rename: atomic)
            os.replace(run.checkpoint_file, run.previous_checkpoint_file)
        checkpoint.save(run.checkpoint_file, state_at_step, {"step": at_step, "elapsed_s": elapsed})
        checkpoint_step = at_step

    trackers = open_tracking(step) if open_tracking is not None else None
    bar = _progress_bar(config.steps, step, progress)
    try:
        while step < config.steps:
            n = min(config.log_every, config.steps - step)
            started_at = time.perf_counter()
            new_state, metrics = train_chunk(state, data, n // per_update, lams)
            metrics = jax.tree.map(np.asarray, jax.block_until_ready(metrics))
            seconds = time.perf_counter() - started_at
            if faults.diverges_by(step + n):
                metrics = {**metrics, "critic_loss": np.full_like(metrics["critic_loss"], np.nan)}
            _check_finite(metrics, step + n, member_names, run, checkpoint_step)
            state, step, elapsed = new_state, step + n, elapsed + seconds
            last_metrics = [
                {"step": step, "seed": seed, **member_tags(i), **{k: float(v[i]) for k, v in metrics.items()},
                 "steps_per_s": n / seconds, "wall_clock_s": elapsed}
                for i, seed in enumerate(member_seeds)
            ]
            if config.eval_every and (step % config.eval_every == 0 or step == config.steps):
                curve = curve_point(algo, algo_config, state, member_seeds, config.eval_episodes, env_spec, dataset)
                for row, (ret, score) in zip(last_metrics, curve):
                    row.update(eval_return=ret, eval_normalized=score)
            run.append_metrics(last_metrics)
            if trackers is not None:
                trackers.log_rows(last_metrics)
            if step % config.checkpoint_every == 0 or step == config.steps:
                save_checkpoint(step, state)
            bar.update(n)
            bar.set_postfix(critic=f"{last_metrics[0]['critic_loss']:.3g}", q=f"{last_metrics[0]['q_mean']:.3g}",
                            upd_s=f"{n * len(member_seeds) / seconds:.0f}")
    except KeyboardInterrupt:
        save_checkpoint(step, state)  # the last completed chunk: a Ctrl-C loses nothing
        raise
    finally:
        bar.close()
        if trackers is not None:
            trackers.close()
    return _Fit(state, step, elapsed, last_metrics, resumed_from)


def _restore_checkpoint(run: RunDir, template, log):
    """(state, meta, which file) from the run's last checkpoint, or from the one before it when the last is
    damaged or missing (a kill between the two renames); None when the run has none yet."""
    candidates = [f for f in (run.checkpoint_file, run.previous_checkpoint_file) if f.is_file()]
    problems = []
    for path in candidates:
        try:
            state, meta = checkpoint.load(path, template)
        except RunDirError as err:  # a checksum that does not match, a file cut short, one of another run
            problems.append(str(err))
            log(f"warning: {err}")
            continue
        if path == run.checkpoint_file:
            return state, meta, "checkpoint"
        if run.checkpoint_file.is_file():  # kept aside, so the next save cannot make it the previous one
            os.replace(run.checkpoint_file, run.path / "checkpoint.damaged.msgpack")
        return state, meta, f"{path.name}: the last checkpoint was damaged or missing"
    if problems:
        raise RunDirError(f"{run.path}: no usable checkpoint to resume from: {'; '.join(problems)}; delete the "
                          "directory to train the run again from the start")
    return None


class _MemberTrackers:
    """The trackers of a vmapped group's members: a metrics line goes to its member's run directory."""

    def __init__(self, members: list):
        self.members = members

    def log_rows(self, rows: list[dict]) -> None:
        for row in rows:
            member = self.members[row["member"]]
            if member is not None:
                member.log_rows([_without(row, "member", "lam")])

    def close(self) -> None:
        for member in self.members:
            if member is not None:
                member.close()


def _write_config(run: RunDir, config: TrainConfig, algo_config, tracking, fmt: str) -> None:
    """RUN/config.<fmt>: every setting of the run, resolved; the other format's file, if any, is removed."""
    from orad import config_file

    config_file.write(run.path / f"config.{fmt}", config_file.resolved(config, algo_config, tracking), fmt)
    for other in {"toml", "yaml"} - {fmt}:
        (run.path / f"config.{other}").unlink(missing_ok=True)


def _steady_rate(run: RunDir, step: int, seeds, elapsed: float) -> float:
    """Gradient steps per second summed over seeds: the median over the run's logged chunks of their rate. A
    process stopped mid-run (SIGSTOP, a laptop's suspend, a machine shared with a heavier job for a while)
    inflates the chunks it spans, not the median, so the training-cost tables do not count the pause; neither
    does the first chunk's compile. Without logged chunks: steps over the loop's whole time."""
    rates = [row["steps_per_s"] for row in run.read_metrics() if row.get("seed") == seeds[0] and "steps_per_s" in row]
    if rates:
        return float(np.median(rates)) * len(seeds)
    return step * len(seeds) / elapsed if elapsed else 0.0


def _write_result(run: RunDir, step: int, seeds, elapsed: float, last_metrics: list[dict]) -> dict:
    result = {
        "steps": step,
        "seeds": list(seeds),
        "wall_clock_s": elapsed,
        "updates_per_s": _steady_rate(run, step, seeds, elapsed),
        "machine": machine.describe(),
        "final_metrics": last_metrics,
        "orad_version": __version__,
    }
    fileio.write_json(run.result_file, result)
    return result


def _identity(config: TrainConfig, algo_config, env_spec, dataset: Dataset) -> dict:
    """What makes two runs the same run (a directory holding another identity is refused, not overwritten)."""
    return {
        # the learning-curve evaluations do not change the trained numbers: not part of the run's identity
        "train": {**_without(_jsonable(config), "eval_every", "eval_episodes"), "algo_config": _jsonable(algo_config),
                  "defense": _defense_identity(config.resolved_defense)},
        "env": env_spec.name,
        "dataset": {"source": dataset.source, "transitions": dataset.size, "sha256": dataset_fingerprint(dataset)},
    }


def _same_run_on_other_build(run: RunDir, identity: dict, dataset: str) -> bool:
    """Whether `run` holds this run trained on another build of the named dataset `dataset` (identities equal
    but for the data's fingerprint). A dataset given as a file is never another build: its bytes are the data."""
    from orad.data import builder

    if dataset not in builder.NAMES or not run.run_file.is_file():
        return False
    stored = _upgrade_identity(run.read_json(run.run_file).get("identity", {}))
    stored_data = stored.get("dataset", {})
    return (_without(stored, "dataset") == _without(identity, "dataset")
            and _without(stored_data, "sha256") == _without(identity["dataset"], "sha256")
            and stored_data.get("sha256") != identity["dataset"]["sha256"])


def _defense_identity(defense: DefenseConfig) -> dict:
    """The defense part of a run's identity; an undefended run has no conventions (they change nothing)."""
    values = _jsonable(defense)
    return _without(values, *CONVENTIONS) if defense.kind == "none" else values


def _upgrade_identity(stored: dict) -> dict:
    """A run.json identity as orad <= 0.2 wrote it, read with the defense conventions that version used."""
    defense = stored.get("train", {}).get("defense")
    if isinstance(defense, dict) and defense.get("kind", "none") != "none":
        return {**stored, "train": {**stored["train"], "defense": upgrade_legacy(defense)}}
    return stored


def _without_member(config: TrainConfig, algo_config) -> tuple:
    """A config's settings other than its seed and lambda (runs that share them can train as one program)."""
    defense = dataclasses.replace(config.resolved_defense, lam=0.0)
    return (dataclasses.replace(config, seeds=(), defense=defense, algo_config=None), algo_config)


def curve_point(algo: Algorithm, algo_config, state, seeds, episodes: int, env_spec, dataset: Dataset):
    """(mean return, mean normalized score) per seed of the networks as they are now: a clean evaluation of
    `eval_episodes` episodes from the fixed evaluation seeds, so the points of a learning curve compare."""
    from orad.evaluation import evaluate
    from orad.policy import policy_from_state

    result = evaluate(policy_from_state(algo, algo_config, env_spec, seeds, state, dataset), episodes=episodes)
    return [(float(r.mean()), float(n.mean())) for r, n in zip(result.returns, result.normalized)]


def save_policy(run: RunDir, algo: Algorithm, algo_config, state, seeds, env_spec, dataset: Dataset,
                defense: DefenseConfig | None = None) -> None:
    """The trained actors and critics of all seeds with the data's observation statistics: the normalization
    the policy needs, and the observation range attacks may clip perturbed observations to."""
    from orad.policy import policy_from_state

    policy = policy_from_state(algo, algo_config, env_spec, seeds, state, dataset)
    meta = {
        "algo": algo.name,
        "algo_config": _jsonable(algo_config),
        "defense": _jsonable(defense or DefenseConfig()),
        "env": env_spec.name,
        "seeds": list(seeds),
        "obs_mean": policy.obs_mean.tolist(),
        "obs_std": policy.obs_std.tolist(),
        "obs_min": policy.obs_min.tolist(),
        "obs_max": policy.obs_max.tolist(),
    }
    params = {"actor": policy.actor_params, "critic": policy.critic_params}
    checkpoint.save(run.policy_file, params, meta)


def _check_finite(metrics: dict, step: int, member_names, run: RunDir, checkpoint_step: int | None) -> None:
    for name, values in metrics.items():
        bad = ~np.isfinite(values) | (np.abs(values) > 1e8)
        if bad.any():
            member = member_names[int(np.flatnonzero(bad)[0])]
            kept = f"the last good checkpoint (step {checkpoint_step}) is kept in {run.checkpoint_file}" \
                if checkpoint_step is not None else "no checkpoint had been written yet"
            raise DivergenceError(
                f"training diverged: {name} = {float(values[bad][0])} for {member} by step {step}; stopped, "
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
    """A run's result file as a TrainResult. The rate is recomputed by today's rule from the run's own metrics:
    a run finished under an older rule (before 2026-12-16, a mean that counted pauses) keeps that number in its
    file, and must not hand it to a sweep that reopens the run."""
    return TrainResult(
        run_dir=run.path,
        steps=int(result["steps"]),
        seeds=tuple(result["seeds"]),
        wall_clock_s=float(result["wall_clock_s"]),
        updates_per_s=_steady_rate(run, int(result["steps"]), result["seeds"], float(result["wall_clock_s"])),
        final_metrics=list(result["final_metrics"]),
        resumed_from=resumed_from,
        machine=result.get("machine"),
    )
