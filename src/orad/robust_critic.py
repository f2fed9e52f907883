"""Q_R for the robust critic attack (paper Sec. 4.2): a critic of the deployed policy fitted on test rollouts.

The attacker examines the policy in the test environment with a small budget (paper: 10k transitions; the
authors' code: 100k with Gaussian exploration noise 0.1 and 150k TD steps), then fits, SARSA-style,
    L_R = E[(r + gamma (1 - done) min_j Q'_Rj(s', a') - Q_Ri(s, a))^2]
        + lambda E[max_{a^ in B(a, eps_a)} (Q_Ri(s, a^) - Q_Ri(s, a))^2]
averaged over twin critics i, with target networks (Polyak tau) and the inner max by PGD on the action
(inside the action bound). As in the authors' code, a' is the buffer's next action (SARSA: what the examined
policy did next) and the target is the twin minimum; the attack minimizes the first critic (as the critic
attack does). `next_action="policy"` uses pi(s') instead, `critics=1` a single critic (orad <= 0.2 did both).
Where the buffer has no next action (an episode cut by the time limit or by the end of the budget) pi(s') is
used. Fitted critics are cached next to the policy, keyed by seed and settings, so evaluations do not refit;
a fit in progress keeps its state and its examination there, so it resumes, also on another machine.

The inner PGD starts at a uniform random point of B(a, eps_a), not at a: at a^ = a the gradient of
(Q_R(s, a^) - Q_R(s, a))^2 is exactly 0, sign(0) = 0, and sign-PGD would never move (orad <= 0.2 did that, so
its Q_R was fitted by plain TD; FIT_VERSION is part of the cache key, so no such cache is reused). The fit
records, per chunk, the TD error and the smoothness term, so a zero term cannot go unnoticed again.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from orad import checkpoint, replay
from orad.envs import make_env
from orad.errors import ConfigError, RunDirError
from orad.nets import CriticEnsemble
from orad.options import option
from orad.policy import Policy

# Changes whenever the same settings would fit a different Q_R (2: the inner max starts at a random point of the
# action ball; twin critics and the buffer's next action became settings). Part of the cache key and of the
# evaluation protocol stored with robust-critic results.
FIT_VERSION = 2
# A fit runs in this many compiled chunks, saving its state after each (a killed fit resumes). Each chunk's PRNG
# keys come from its index, so the number of chunks is part of what a fit computes: changing it changes every
# fit, so bump FIT_VERSION with it.
FIT_CHUNKS = 10


@dataclass(frozen=True)
class RobustCriticConfig:
    transitions: int = option(10_000, "examination budget: test-environment transitions per seed (paper: 10k)")
    episodes: int = option(10, "parallel examination slots per seed, each at most one episode-length of steps "
                           "(an episode that ends early is followed by a new one in its slot)")
    exploration_noise: float = option(0.1, "std of Gaussian action noise while examining (authors' code)")
    fit_steps: int = option(150_000, "TD steps fitting Q_R (the authors' code's 150k; the paper gives none; "
                                     "~35 min on one CPU core, 20k: ~3.6 min)")
    batch_size: int = option(256, "mini-batch size of the fit")
    lr: float = option(3e-4, "Adam learning rate of the fit")
    discount: float = option(0.99, "discount factor")
    tau: float = option(0.005, "Polyak rate of Q_R's target network")
    smoothing: float = option(1.0, "lambda: weight of the action-smoothness term")
    action_eps: float = option(0.05, "radius of B(a, eps_a) in action units")
    action_steps: int = option(5, "PGD steps of the inner max over actions")
    hidden: tuple[int, ...] = option((256, 256), "hidden widths of Q_R")
    critics: int = option(2, "critics of Q_R: 2 (twins, target the minimum; the authors' code) or 1")
    next_action: str = option("buffer", "SARSA's a' in the target: buffer (what the examined policy did next; the "
                                        "authors' code) or policy (pi(s'))")

    def validate(self, max_episode_steps: int) -> RobustCriticConfig:
        if self.next_action not in ("buffer", "policy"):
            raise ConfigError(f"robust critic: next_action must be buffer or policy (got {self.next_action!r})")
        for name in ("transitions", "episodes", "fit_steps", "batch_size", "critics"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"robust critic: {name} must be positive (got {getattr(self, name)})")
        if self.action_steps < 0 or not self.hidden or min(self.hidden) <= 0:
            raise ConfigError(f"robust critic: action_steps must be >= 0 and hidden widths positive (got "
                              f"{self.action_steps}, {self.hidden})")
        bounds = {"lr": (0.0, False), "tau": (0.0, False), "smoothing": (0.0, True), "action_eps": (0.0, True),
                  "exploration_noise": (0.0, True), "discount": (0.0, True)}  # name: (lower bound, bound allowed)
        for name, (lower, allowed) in bounds.items():
            value = getattr(self, name)
            if not (math.isfinite(value) and (value >= lower if allowed else value > lower)):
                raise ConfigError(f"robust critic: {name} must be a finite number {'>=' if allowed else '>'} "
                                  f"{lower:g} (got {value})")
        if self.discount > 1 or self.tau > 1:
            raise ConfigError(f"robust critic: discount and tau must be at most 1 (got {self.discount}, {self.tau})")
        if self.fit_steps % FIT_CHUNKS:
            raise ConfigError(f"robust critic: fit_steps must be a multiple of {FIT_CHUNKS} (the fit runs in "
                              f"{FIT_CHUNKS} chunks; got {self.fit_steps})")
        if self.transitions > self.episodes * max_episode_steps:
            raise ConfigError(
                f"robust critic: a buffer of {self.transitions} transitions is more than {self.episodes} examination "
                f"episodes of at most {max_episode_steps} steps allow; raise episodes (--rc-episodes) or lower "
                f"transitions (--rc-transitions)"
            )
        return self

    def summary(self) -> str:
        """The fit in a few words, for the protocol a report states (the key alone is a hash): its length, its
        buffer, and every other setting that differs from orad's default."""
        others = [f"{f.name} {getattr(self, f.name)}" for f in fields(self)
                  if f.name not in ("fit_steps", "transitions") and getattr(self, f.name) != f.default]
        return ", ".join([f"{_count(self.fit_steps)} TD steps on {_count(self.transitions)} transitions", *others])

    def key(self) -> str:
        """The cache key: settings and FIT_VERSION (a Q_R fitted by other code is never reused)."""
        settings = {**asdict(self), "fit_version": FIT_VERSION}
        return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]


def _count(n: int) -> str:
    return f"{n // 1000}k" if n >= 1000 and n % 1000 == 0 else str(n)


def _q_net(config: RobustCriticConfig) -> CriticEnsemble:
    return CriticEnsemble(config.hidden, num=config.critics)


def _q_all(config: RobustCriticConfig):
    """Every critic of Q_R: (params, obs, action) -> (critics, B)."""
    return lambda params, obs, action: _q_net(config).apply({"params": params}, obs, action)


def robust_q(config: RobustCriticConfig):
    """Q_R(params, obs, action) -> (B,), as the attacks call it: the first critic."""
    q_all = _q_all(config)
    return lambda params, obs, action: q_all(params, obs, action)[0]


class Examination(struct.PyTreeNode):
    """The examination buffer R of every seed (leading axis = seeds, then N transitions), normalized as the
    policy sees it, with SARSA's next action: the action taken at the next step of the same episode."""

    obs: jnp.ndarray
    action: jnp.ndarray
    reward: jnp.ndarray
    next_obs: jnp.ndarray
    done: jnp.ndarray
    next_action: jnp.ndarray  # meaningful where has_next_action
    has_next_action: jnp.ndarray  # 0.0 where the episode ended at this step or the budget ran out

    @property
    def size(self) -> int:
        return self.reward.shape[-1]


def collect(policy: Policy, config: RobustCriticConfig, seed: int) -> Examination:
    """`transitions` examination transitions per seed (normalized as the policy sees them); leading axis = seeds.

    Each seed's policy runs `episodes` environments back to back with Gaussian action noise; all seeds step
    together so one jitted actor call serves the whole (seeds, episodes) batch.
    """
    spec, n_seeds, slots = policy.env, len(policy.seeds), config.episodes
    per_slot = -(-config.transitions // slots)
    rng = np.random.default_rng(seed)
    envs = [[make_env(spec) for _ in range(slots)] for _ in range(n_seeds)]
    obs = np.stack([[env.reset(seed=seed * 10_000 + e)[0] for e, env in enumerate(row)] for row in envs])
    obs = obs.astype(np.float32)
    resets = 0
    rows = {k: [] for k in ("obs", "action", "reward", "next_obs", "done", "continues")}
    for _ in range(per_slot):
        action = policy.act_all_seeds(obs)
        action = np.clip(action + config.exploration_noise * rng.standard_normal(action.shape), -1.0, 1.0)
        step_rows = {"obs": obs.copy(), "action": action.astype(np.float32),
                     "reward": np.zeros((n_seeds, slots), np.float32), "next_obs": np.zeros_like(obs),
                     "done": np.zeros((n_seeds, slots), np.float32),
                     "continues": np.ones((n_seeds, slots), np.float32)}
        for s in range(n_seeds):
            for e in range(slots):
                o, r, terminated, truncated, _ = envs[s][e].step(action[s, e])
                step_rows["next_obs"][s, e], step_rows["reward"][s, e] = o, r
                step_rows["done"][s, e] = float(terminated)
                if terminated or truncated:
                    step_rows["continues"][s, e] = 0.0
                    resets += 1
                    o, _ = envs[s][e].reset(seed=seed * 10_000 + slots + resets)
                obs[s, e] = o
        for key, value in step_rows.items():
            rows[key].append(value)
    for row in envs:
        for env in row:
            env.close()

    # SARSA's a' of step t is the action of step t + 1 in the same slot, if the episode went on
    rows["next_action"] = rows["action"][1:] + [np.zeros_like(rows["action"][0])]
    rows["has_next_action"] = rows["continues"][:-1] + [np.zeros_like(rows["continues"][0])]

    def per_seed(key):  # (T, S, E, ...) -> (S, T * E, ...)[:, :transitions]
        array = np.stack(rows[key], axis=1)
        return array.reshape(n_seeds, -1, *array.shape[3:])[:, : config.transitions]

    return Examination(
        obs=jnp.asarray(policy.normalize(per_seed("obs"))),
        action=jnp.asarray(per_seed("action")),
        reward=jnp.asarray(per_seed("reward")),
        next_obs=jnp.asarray(policy.normalize(per_seed("next_obs"))),
        done=jnp.asarray(per_seed("done")),
        next_action=jnp.asarray(per_seed("next_action")),
        has_next_action=jnp.asarray(per_seed("has_next_action")),
    )


def max_action_gap(q, params, obs, action, key, config: RobustCriticConfig):
    """E over the batch of max_{a^ in B(a, eps_a) ∩ [-1, 1]} (Q_R(s, a^) - Q_R(s, a))^2, the inner max by
    sign-PGD from a uniform random start in the ball (see the module text: a start at a^ = a never moves)."""
    lo = jnp.maximum(action - config.action_eps, -1.0)
    hi = jnp.minimum(action + config.action_eps, 1.0)
    q_clean = jax.lax.stop_gradient(q(params, obs, action))
    gap = lambda a: ((q(params, obs, a) - q_clean) ** 2).sum()  # noqa: E731
    step = 2.5 * config.action_eps / max(config.action_steps, 1)
    start = jax.random.uniform(key, action.shape, minval=lo, maxval=hi)
    a_hat = jax.lax.fori_loop(
        0, config.action_steps, lambda _, a: jnp.clip(a + step * jnp.sign(jax.grad(gap)(a)), lo, hi), start
    )
    a_hat = jax.lax.stop_gradient(a_hat)
    return ((q(params, obs, a_hat) - q(params, obs, action)) ** 2).mean()


class FitResult(NamedTuple):
    params: Any  # Q_R parameters, leading axis = seeds
    td_error: np.ndarray  # (S, chunks) mean squared TD error per chunk
    relative_td_error: np.ndarray  # (S, chunks) squared TD error over squared targets
    smoothness: np.ndarray  # (S, chunks) the action-smoothness term max_a^ (Q_R(s,a^) - Q_R(s,a))^2


def initial_state(config: RobustCriticConfig, obs_dim: int, act_dim: int, n_seeds: int, seed: int):
    """(params, target params, Adam state) of a fresh fit, each with a leading seed axis."""
    adam = optax.adam(config.lr)

    def init(key):
        params = _q_net(config).init(key, jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim)))["params"]
        return params, params, adam.init(params)

    return jax.vmap(init)(jax.random.split(jax.random.key(seed), n_seeds))


def fit_inputs(policy: Policy, buffers: Examination, config: RobustCriticConfig, seed: int):
    """What the fit starts from: (state = (params, target params, Adam state), each with a leading seed axis;
    the buffers as replay.Transition; SARSA's next action a' per transition)."""
    n_seeds = len(policy.seeds)
    state = initial_state(config, buffers.obs.shape[-1], buffers.action.shape[-1], n_seeds, seed)

    # The policy is fixed during the fit, so pi(s') is computed once per transition, not once per sampled batch
    # (for BCQ, 10 VAE decodes per state: most of the fit's time). Deterministic actors give the same numbers
    # either way; BCQ's sampled selector is drawn once per transition, from a fixed key.
    @jax.jit
    def policy_actions(actor_params, next_obs, key):  # one seed: (N, o) -> (N, a), in blocks to bound memory
        one = lambda ok: policy.act_normalized(actor_params, ok[0][None], ok[1])[0]  # noqa: E731
        return jax.lax.map(one, (next_obs, jax.random.split(key, next_obs.shape[0])), batch_size=1024)

    next_actions = jnp.stack([policy_actions(jax.tree.map(lambda x: x[s], policy.actor_params), buffers.next_obs[s],
                                             jax.random.fold_in(jax.random.key(seed + 2), s))
                              for s in range(n_seeds)])
    if config.next_action == "buffer":  # SARSA: what the examined policy did next, where the buffer has it
        next_actions = jnp.where(buffers.has_next_action[..., None] > 0, buffers.next_action, next_actions)
    transitions = replay.Transition(buffers.obs, buffers.action, buffers.reward, buffers.next_obs, buffers.done)
    return state, transitions, next_actions


def fit_chunk(config: RobustCriticConfig):
    """The compiled fit: (state, transitions, next actions, step keys (S, steps)) -> (state, per seed the mean
    squared TD error, relative TD error and smoothness term over those steps), every seed at once (vmapped)."""
    q = _q_all(config)
    adam = optax.adam(config.lr)

    @jax.jit
    def chunk(state, buffer, next_actions, step_keys):
        def one_seed(st, buf, next_act, ks):
            def body(carry, key):
                params, target, opt = carry
                sample_key, gap_key = jax.random.split(key)
                batch, next_action = replay.sample((buf, next_act), sample_key, config.batch_size, size=buf.size)
                next_q = q(target, batch.next_obs, next_action).min(axis=0)
                y = jax.lax.stop_gradient(batch.reward + config.discount * (1.0 - batch.done) * next_q)

                def loss_fn(p):
                    td = ((q(p, batch.obs, batch.action) - y) ** 2).mean()  # over critics and batch
                    smooth = max_action_gap(q, p, batch.obs, batch.action, gap_key, config)
                    return td + config.smoothing * smooth, (td, smooth)

                (_, (td, smooth)), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
                updates, opt = adam.update(grads, opt, params)
                params = optax.apply_updates(params, updates)
                # Relative TD error: the squared TD error over the squared targets. The absolute error grows
                # while the values rise from 0 to their scale; the relative one measures how well Q_R fits.
                return ((params, optax.incremental_update(params, target, config.tau), opt),
                        (td, td / (y**2).mean(), smooth))

            st, (tds, relative, smooth) = jax.lax.scan(body, st, ks)
            return st, (tds.mean(), relative.mean(), smooth.mean())

        return jax.vmap(one_seed)(state, buffer, next_actions, step_keys)

    return chunk


def chunk_step_keys(seed: int, chunk: int, n_seeds: int, per_chunk: int) -> jax.Array:
    """The TD steps' keys of one chunk of the fit, (n_seeds, per_chunk): they depend only on the chunk's index,
    so a resumed fit draws what the uninterrupted one drew, and row s is seed s's whatever the seeds fitted."""
    keys = jax.random.split(jax.random.fold_in(jax.random.key(seed + 1), chunk), n_seeds * per_chunk)
    return keys.reshape(n_seeds, per_chunk)


def fit(policy: Policy, buffers: Examination, config: RobustCriticConfig, seed: int, chunks: int = FIT_CHUNKS,
        resume=None, after_chunk=None):
    """Fit Q_R for every seed at once (vmapped): (params with a leading seed axis, and per seed and chunk the
    squared TD error, the relative TD error and the smoothness term, each (S, chunks)).

    `after_chunk(done, state, metrics)` is called after each chunk (done: chunks finished; metrics: per chunk,
    [td, relative, smoothness], each (S,)); `resume=(done, state, metrics)` continues from such a call, and the
    result is bit for bit the uninterrupted fit's (each chunk's keys depend only on its index)."""
    state, transitions, next_actions = fit_inputs(policy, buffers, config, seed)
    chunk = fit_chunk(config)
    n_seeds, per_chunk = len(policy.seeds), max(1, config.fit_steps // chunks)
    start, per_chunk_metrics = 0, []
    if resume is not None:
        start, state, per_chunk_metrics = resume[0], resume[1], list(resume[2])
    for c in range(start, chunks):
        state, metrics = chunk(state, transitions, next_actions, chunk_step_keys(seed, c, n_seeds, per_chunk))
        per_chunk_metrics.append([np.asarray(m) for m in metrics])
        if after_chunk is not None:
            after_chunk(c + 1, state, per_chunk_metrics)
    td_errors, relative_errors, smoothness = (np.stack(m, axis=1) for m in zip(*per_chunk_metrics))
    return FitResult(state[0], td_errors, relative_errors, smoothness)


def cache_file(run_dir: str | Path, config: RobustCriticConfig, seed: int) -> Path:
    return Path(run_dir) / "robust_critic" / f"qr_{config.key()}_seed{seed}.msgpack"


def partial_file(run_dir: str | Path, config: RobustCriticConfig, seed: int) -> Path:
    """A fit in progress: its state after the last finished chunk (removed once the cache is written)."""
    return cache_file(run_dir, config, seed).with_suffix(".partial.msgpack")


def examination_file(run_dir: str | Path, config: RobustCriticConfig, seed: int) -> Path:
    """The examination a fit in progress was made on (removed with the partial file once the cache is written).
    Kept because a fit may resume on another machine, in a run directory carried there (benchmarks/paper_cpu.sh):
    its CPU may step MuJoCo and the actor to other last bits, so examining the policy again could give another
    buffer, on which the partial fit cannot go on."""
    return cache_file(run_dir, config, seed).with_suffix(".examination.msgpack")


def _remove_progress(run_dir: str | Path, config: RobustCriticConfig, seed: int) -> None:
    """Remove what a fit keeps while it runs (its partial state and its examination): the cache is written."""
    partial_file(run_dir, config, seed).unlink(missing_ok=True)
    examination_file(run_dir, config, seed).unlink(missing_ok=True)


def _examination(policy: Policy, run_dir: str | Path, config: RobustCriticConfig, seed: int, log) -> Examination:
    """The saved examination of this policy if there is one, else a new one (saved before the fit starts)."""
    path = examination_file(run_dir, config, seed)
    if path.is_file():
        per_seed = (len(policy.seeds), config.transitions)
        obs, act = np.zeros((*per_seed, policy.env.obs_dim), np.float32), np.zeros((*per_seed, policy.env.act_dim),
                                                                                 np.float32)
        scalar = np.zeros(per_seed, np.float32)
        template = Examination(obs=obs, action=act, reward=scalar, next_obs=obs, done=scalar, next_action=act,
                               has_next_action=scalar)  # also checks that the file's shapes fit this examination
        try:
            buffers, meta = checkpoint.load(path, template)
            if meta.get("policy") != policy.digest:
                raise ValueError("it is of another policy")
            log(f"robust critic: the policy's examination is read from {path}")
            return buffers
        except (RunDirError, ValueError) as err:
            log(f"warning: the saved examination {path} is not used ({err}); examining the policy again")
    log(f"robust critic: examining the policy for {config.transitions} transitions per seed")
    buffers = collect(policy, config, seed)
    checkpoint.save(path, buffers, {"policy": policy.digest})
    return buffers


def _buffer_digest(buffers: Examination) -> str:
    """Which examination a partial fit was made on: a resumed fit must see the same buffer."""
    return hashlib.sha256(b"".join(np.asarray(x).tobytes() for x in jax.tree.leaves(buffers))).hexdigest()[:16]


def robust_critic_params(policy: Policy, run_dir: str | Path, config: RobustCriticConfig, seed: int = 0,
                         log=lambda _: None):
    """Q_R parameters for every seed of `policy` (leading axis = seeds), fitted once and cached in `run_dir`.
    A fit saves its progress after every chunk, so a fit that was killed resumes where it stopped."""
    from orad import fileio
    from orad.faults import kill_point

    config.validate(policy.env.max_episode_steps)
    path, partial = cache_file(run_dir, config, seed), partial_file(run_dir, config, seed)
    obs_dim, act_dim = policy.env.obs_dim, policy.env.act_dim
    fresh = initial_state(config, obs_dim, act_dim, len(policy.seeds), seed)  # the template of what is loaded
    template = fresh[0]
    if path.is_file() and path.with_suffix(".json").is_file():  # the parameters are written last
        try:
            params, info = checkpoint.load(path, template)[0], json.loads(path.with_suffix(".json").read_text())
            _remove_progress(run_dir, config, seed)  # left when a fit was killed just after writing its cache
            return params, info
        except (RunDirError, ValueError) as err:  # a damaged cache: fitted again (deterministic), never used
            log(f"warning: {err}; fitting Q_R again")
    log(f"robust critic: fitting Q_R, {config.fit_steps} TD steps (cached in {path.parent})")
    path.parent.mkdir(parents=True, exist_ok=True)  # before the first chunk: `orad sweep --status` reads it
    buffers = _examination(policy, run_dir, config, seed, log)
    digest = _buffer_digest(buffers)
    per_chunk = max(1, config.fit_steps // FIT_CHUNKS)
    resume = None
    if partial.is_file():
        try:
            state, meta = checkpoint.load(partial, fresh)
            if meta.get("buffer") != digest:
                raise ValueError("it was made on another examination buffer")
            done, metrics = meta.get("done"), meta.get("metrics")
            if meta.get("chunks") != FIT_CHUNKS or not (isinstance(done, int) and 0 < done < FIT_CHUNKS
                                                        and isinstance(metrics, list) and len(metrics) == done):
                raise ValueError("its record of the chunks done does not fit this fit")
            resume = (done, state, [[np.asarray(m, np.float32) for m in chunk] for chunk in metrics])
            log(f"robust critic: resuming the fit from {done * per_chunk}/{config.fit_steps} TD steps")
        except (RunDirError, ValueError, KeyError, TypeError, OSError) as err:
            log(f"warning: the fit in progress in {partial} cannot be resumed ({err}); fitting from the start")

    def after_chunk(done, state, metrics):
        if done < FIT_CHUNKS:  # the last chunk's state is the result, written below
            checkpoint.save(partial, state, {"done": done, "chunks": FIT_CHUNKS, "buffer": digest,
                                             "metrics": [[m.tolist() for m in chunk] for chunk in metrics]})
            kill_point("robust_critic.after_chunk")
        log(f"robust critic: {done * per_chunk}/{config.fit_steps} TD steps, relative TD error "
            f"{float(np.mean(metrics[-1][1])):.3g}")

    result = fit(policy, buffers, config, seed, chunks=FIT_CHUNKS, resume=resume, after_chunk=after_chunk)
    params = result.params
    info = {"config": asdict(config), "fit_version": FIT_VERSION, "seed": seed,
            "td_error_per_chunk": result.td_error.tolist(),
            "relative_td_error_per_chunk": result.relative_td_error.tolist(),
            "smoothness_per_chunk": result.smoothness.tolist()}
    fileio.write_json(path.with_suffix(".json"), info)
    kill_point("robust_critic.between_files")
    checkpoint.save(path, params, {"seed": seed})  # last: its presence means the cache is complete
    _remove_progress(run_dir, config, seed)
    return params, info
