"""Online SAC training of behaviour policies, resumable at any point, with snapshots along the way.

The loop follows rlkit (which D4RL used): collect `steps_per_loop` environment steps with the current
stochastic policy, then do as many gradient updates (one compiled `lax.scan`) on mini-batches from the replay
buffer; the first `warmup_steps` steps use uniform random actions. Every `snapshot_every` steps the actor is
saved (small, float16: these are the behaviour policies the zoo is made of) and scored on a few stochastic
episodes; every `checkpoint_every` steps the whole state (networks, optimizers, temperature, replay buffer,
RNG states, counters) is written atomically, so a run killed at any moment resumes from there. On resume the
interrupted episode is not continued: a new one starts (the environment's internal state is not saved).

    RUN_DIR/sac_state.msgpack   SAC state + counters        RUN_DIR/buffer.npz     replay buffer (filled part)
    RUN_DIR/snapshots/step_XXXXXXXX.msgpack                  RUN_DIR/snapshots.jsonl  step, stochastic return
    RUN_DIR/metrics.jsonl       losses, alpha, episode returns per loop
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


from orad import checkpoint, fileio, jaxsetup, replay
from orad.algos import sac
from orad.envs import EnvSpec, get_env, make_env
from orad.errors import ConfigError
from orad.options import config_from_json, option


@dataclass(frozen=True)
class OnlineSACConfig:
    env: str = option("hopper", "environment to learn")
    total_steps: int = option(1_000_000, "environment steps (= gradient updates after warm-up)")
    seed: int = option(0, "seed of networks, actions and environment resets")
    warmup_steps: int = option(1_000, "initial steps with uniform random actions, before any update")
    steps_per_loop: int = option(1_000, "environment steps, then as many updates, per loop")
    buffer_size: int = option(1_000_000, "replay buffer capacity")
    snapshot_every: int = option(10_000, "steps between actor snapshots (the zoo's path)")
    snapshot_episodes: int = option(5, "stochastic episodes scoring each snapshot")
    checkpoint_every: int = option(50_000, "steps between full checkpoints (buffer included)")
    refill_steps: int = option(10_000, "after a warm start (no buffer), steps of the current policy that refill the "
                               "buffer before updates resume (not counted as training steps)")
    sac: sac.SACConfig = option(sac.SACConfig(), "SAC hyperparameters")

    def validate(self) -> EnvSpec:
        spec = get_env(self.env)
        for name in ("total_steps", "steps_per_loop", "buffer_size", "snapshot_every", "checkpoint_every",
                     "snapshot_episodes"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"--{name.replace('_', '-')} must be positive (got {getattr(self, name)})")
        for name in ("snapshot_every", "checkpoint_every", "warmup_steps", "total_steps"):
            if getattr(self, name) % self.steps_per_loop:
                raise ConfigError(f"--{name.replace('_', '-')} must be a multiple of --steps-per-loop")
        return spec


@functools.partial(jax.jit, donate_argnums=0)
def _write_rows(device: replay.Transition, rows: replay.Transition, start) -> replay.Transition:
    return jax.tree.map(lambda d, r: jax.lax.dynamic_update_slice_in_dim(d, r, start, axis=0), device, rows)


class ReplayBuffer:
    """A ring buffer in host memory, mirrored on the device.

    `device_view` returns all `capacity` rows with one fixed shape (so the compiled update is built once) and
    uploads only the rows added since the last call (in place: the old device buffer is donated).
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.capacity, self.size, self.cursor = capacity, 0, 0
        self._device: replay.Transition | None = None
        self._unsynced = 0  # rows added since the device copy was last updated
        self.arrays = {
            "obs": np.zeros((capacity, obs_dim), np.float32),
            "action": np.zeros((capacity, act_dim), np.float32),
            "reward": np.zeros((capacity,), np.float32),
            "next_obs": np.zeros((capacity, obs_dim), np.float32),
            "done": np.zeros((capacity,), np.float32),
        }

    def add(self, obs, action, reward, next_obs, done) -> None:
        i = self.cursor
        for key, value in zip(self.arrays, (obs, action, reward, next_obs, done)):
            self.arrays[key][i] = value
        self.cursor = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        self._unsynced += 1

    def device_view(self) -> replay.Transition:
        """All `capacity` rows (fixed shape); only the first `size` are ever sampled."""
        if self._device is None or self._unsynced >= self.capacity:
            self._device = replay.Transition(**{k: jnp.asarray(v) for k, v in self.arrays.items()})
        elif self._unsynced:
            start = (self.cursor - self._unsynced) % self.capacity
            pieces = [(start, min(self._unsynced, self.capacity - start))]  # up to the end of the ring ...
            if pieces[0][1] < self._unsynced:
                pieces.append((0, self._unsynced - pieces[0][1]))  # ... and the part that wrapped around
            for first, count in pieces:
                rows = replay.Transition(**{k: v[first:first + count] for k, v in self.arrays.items()})
                self._device = _write_rows(self._device, rows, first)
        self._unsynced = 0
        return self._device

    def save(self, path: Path) -> None:
        with fileio.atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, size=self.size, cursor=self.cursor, **{k: v[: self.size] for k, v in self.arrays.items()})

    def load(self, path: Path) -> None:
        with np.load(path, allow_pickle=False) as f:
            self.size, self.cursor = int(f["size"]), int(f["cursor"])
            for key in self.arrays:
                self.arrays[key][: self.size] = f[key]
        self._device, self._unsynced = None, 0


def _update_loop(config: sac.SACConfig):
    def run(state, data, size, n_updates: int):
        def body(s, _):
            rng, key = jax.random.split(s.rng)
            batch = replay.sample(data, key, config.batch_size, size)
            return sac.update(config, s.replace(rng=rng), batch)

        state, metrics = jax.lax.scan(body, state, None, length=n_updates)
        return state, jax.tree.map(lambda m: m.mean(), metrics)

    return jax.jit(run, static_argnums=3)


def snapshot_params(params):
    """Actor parameters as stored in the zoo: float16 (half the size; the stored policy *is* the behaviour)."""
    return jax.tree.map(lambda p: np.asarray(p, np.float16), params)


def stochastic_return(config: sac.SACConfig, params, spec: EnvSpec, episodes: int, seed: int) -> tuple[float, float]:
    """Mean and std of the return of the stochastic policy over `episodes` episodes (D4RL's behaviour)."""
    from orad.data.rollout import rollout_returns

    returns = rollout_returns(config, params, spec, episodes, seed)
    return float(np.mean(returns)), float(np.std(returns))


BUNDLE_NETWORKS = "networks.msgpack"


def _networks(state: sac.SACState) -> dict:
    return {"actor": state.actor, "critic": state.critic, "critic_target": state.critic_target,
            "log_alpha": state.log_alpha}


def export_bundle(run_dir: str | Path, dest: str | Path, snapshot_stride: int = 20_000) -> Path:
    """A small, committable warm-start bundle of a run: the networks and counters of its last checkpoint
    (no optimizer moments, no replay buffer: ~1.4 MB instead of ~100 MB), its logs, and the snapshots at
    multiples of `snapshot_stride` (the medium-replay path). Sessions that cannot keep local files continue
    a long SAC run from it with `warm_start`."""
    run_dir, dest = Path(run_dir), Path(dest)
    config = json.loads((run_dir / "config.json").read_text())
    spec = get_env(config["env"])
    sac_config = config_from_json(sac.SACConfig, config["sac"])
    template = sac.init(sac_config, jax.random.key(0), spec.obs_dim, spec.act_dim)
    state, meta = checkpoint.load(run_dir / "sac_state.msgpack", template)
    step = int(meta["step"])
    (dest / "snapshots").mkdir(parents=True, exist_ok=True)
    checkpoint.save(dest / BUNDLE_NETWORKS, _networks(state), meta)
    fileio.write_json(dest / "config.json", config)
    for name in ("metrics.jsonl", "snapshots.jsonl"):
        rows = [json.loads(line) for line in (run_dir / name).read_text().splitlines() if line.strip()]
        rows = [r for r in rows if r["step"] <= step and (name == "metrics.jsonl" or r["step"] % snapshot_stride == 0)]
        fileio.write_bytes(dest / name, "".join(json.dumps(r) + "\n" for r in rows).encode())
    kept = {f"step_{r['step']:08d}.msgpack" for r in map(json.loads, (dest / "snapshots.jsonl").read_text().splitlines())}
    for old in (dest / "snapshots").glob("step_*.msgpack"):
        if old.name not in kept:
            old.unlink()
    for name in kept:
        fileio.write_bytes(dest / "snapshots" / name, (run_dir / "snapshots" / name).read_bytes())
    return dest


def _warm_start(out: Path, bundle: Path, state: sac.SACState) -> tuple[sac.SACState, dict]:
    networks, meta = checkpoint.load(bundle / BUNDLE_NETWORKS, _networks(state))
    step = int(meta["step"])
    # A bundle's logs and snapshots may run past its checkpoint (the run went on after it): keep only what the
    # networks have seen, so the continued run does not log those steps twice.
    for name in ("metrics.jsonl", "snapshots.jsonl"):
        fileio.write_bytes(out / name, (bundle / name).read_bytes())
        fileio.truncate_jsonl(out / name, step)
    for snap in (bundle / "snapshots").glob("step_*.msgpack"):
        if int(snap.stem.split("_")[1]) <= step:
            fileio.write_bytes(out / "snapshots" / snap.name, snap.read_bytes())
    return state.replace(**networks), meta


def train_online_sac(config: OnlineSACConfig, out: str | Path, log=print, warm_start: str | Path | None = None) -> Path:
    """Train (or resume from `out`'s checkpoint, or warm-start from a bundle of `export_bundle`)."""
    spec = config.validate()
    jaxsetup.configure()
    out = Path(out)
    (out / "snapshots").mkdir(parents=True, exist_ok=True)
    state_file, buffer_file = out / "sac_state.msgpack", out / "buffer.npz"
    env = make_env(spec)
    buffer = ReplayBuffer(config.buffer_size, spec.obs_dim, spec.act_dim)
    state = sac.init(config.sac, jax.random.key(config.seed), spec.obs_dim, spec.act_dim)
    rng = np.random.default_rng(config.seed)
    step, episodes, elapsed = 0, 0, 0.0
    if state_file.is_file() and buffer_file.is_file():
        state, meta = checkpoint.load(state_file, state)
        step, episodes, elapsed = int(meta["step"]), int(meta["episodes"]), float(meta["elapsed_s"])
        rng.bit_generator.state = json.loads(meta["numpy_rng"])
        buffer.load(buffer_file)
        for log_file in ("metrics.jsonl", "snapshots.jsonl"):
            fileio.truncate_jsonl(out / log_file, step)
        fileio.write_json(out / "config.json", _jsonable(config))  # a resume may raise --total-steps
        log(f"resuming online SAC on {spec.gym_id} from step {step}/{config.total_steps}")
    elif warm_start is not None:
        bundle = Path(warm_start)
        if not (bundle / BUNDLE_NETWORKS).is_file():
            raise ConfigError(f"--warm-start {bundle}: not a bundle (no {BUNDLE_NETWORKS})")
        state, meta = _warm_start(out, bundle, state)
        step, episodes, elapsed = int(meta["step"]), int(meta["episodes"]), float(meta["elapsed_s"])
        rng.bit_generator.state = json.loads(meta["numpy_rng"])
        fileio.write_json(out / "config.json", _jsonable(config))
        refill = config.refill_steps
        log(f"warm start of online SAC on {spec.gym_id} at step {step} from {bundle}: fresh Adam moments, "
            f"refilling the replay buffer with {refill} steps of the current policy")
        _refill(buffer, env, state, config, spec, rng, refill, seed=config.seed * 7 + step)
        with open(out / "metrics.jsonl", "a") as f:
            f.write(json.dumps({"step": step, "warm_start": str(bundle), "refill_steps": refill}) + "\n")
    else:
        fileio.write_json(out / "config.json", _jsonable(config))
    updates = _update_loop(config.sac)
    # One small jitted call per step gives the Gaussian's parameters; the noise comes from the numpy RNG
    # (checkpointed), which avoids building a PRNG key per environment step.
    gaussian = jax.jit(lambda p, o: sac.gaussian_params(config.sac, p, o))
    obs, _ = env.reset(seed=config.seed * 1_000_003 + episodes)
    episode_return, recent_returns = 0.0, []
    while step < config.total_steps:
        started = time.perf_counter()
        for _ in range(config.steps_per_loop):
            if step < config.warmup_steps:
                action = rng.uniform(-1.0, 1.0, spec.act_dim).astype(np.float32)
            else:
                action = _behaviour_action(gaussian, state.actor, obs, rng)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            buffer.add(obs, action, reward, next_obs, float(terminated))
            episode_return += reward
            step += 1
            obs = next_obs
            if terminated or truncated:
                episodes += 1
                recent_returns = (recent_returns + [episode_return])[-10:]
                episode_return = 0.0
                obs, _ = env.reset(seed=config.seed * 1_000_003 + episodes)
        metrics = {}
        if step >= config.warmup_steps:
            state, metrics = updates(state, buffer.device_view(), jnp.int32(buffer.size), config.steps_per_loop)
            metrics = {k: float(v) for k, v in metrics.items()}
        elapsed += time.perf_counter() - started
        row = {"step": step, "episodes": episodes, "recent_return": float(np.mean(recent_returns or [0.0])),
               "steps_per_s": config.steps_per_loop / (time.perf_counter() - started), "elapsed_s": elapsed, **metrics}
        with open(out / "metrics.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        if step % config.snapshot_every == 0:
            params = snapshot_params(state.actor)
            checkpoint.save(out / "snapshots" / f"step_{step:08d}.msgpack", params, {"step": step})
            mean, std = stochastic_return(config.sac, params, spec, config.snapshot_episodes, seed=10_000 + step)
            with open(out / "snapshots.jsonl", "a") as f:
                f.write(json.dumps({"step": step, "return_mean": mean, "return_std": std}) + "\n")
            log(f"step {step}: snapshot return {mean:.0f} +- {std:.0f} (last 10 train episodes "
                f"{row['recent_return']:.0f}), {row['steps_per_s']:.0f} steps/s")
        if step % config.checkpoint_every == 0 or step == config.total_steps:
            buffer.save(buffer_file)
            checkpoint.save(state_file, state, {"step": step, "episodes": episodes, "elapsed_s": elapsed,
                                                "numpy_rng": json.dumps(rng.bit_generator.state)})
    (out / "done").write_text(f"{step}\n")
    return out


def _behaviour_action(gaussian, actor_params, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """a = tanh(mean + std * noise), the noise drawn from the (checkpointed) numpy RNG."""
    mean, log_std = (np.asarray(x) for x in gaussian(actor_params, jnp.asarray(obs, jnp.float32)))
    return np.tanh(mean + np.exp(log_std) * rng.standard_normal(mean.shape)).astype(np.float32)


def _refill(buffer: ReplayBuffer, env, state, config: OnlineSACConfig, spec: EnvSpec, rng, steps: int, seed: int):
    gaussian = jax.jit(lambda p, o: sac.gaussian_params(config.sac, p, o))
    obs, _ = env.reset(seed=seed)
    for i in range(steps):
        action = _behaviour_action(gaussian, state.actor, obs, rng)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs, action, reward, next_obs, float(terminated))
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset(seed=seed + i + 1)


def _jsonable(obj):
    return {f.name: (_jsonable(v) if dataclasses.is_dataclass(v := getattr(obj, f.name)) else
                     list(v) if isinstance(v, tuple) else v) for f in dataclasses.fields(obj)}
