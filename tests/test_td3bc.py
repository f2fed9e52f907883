"""TD3+BC's update against hand-written references on tiny batches, and scan/vmap equivalences."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from orad.algos import get_algorithm, td3bc
from orad.nets import CriticEnsemble, DeterministicActor
from orad.replay import Transition
from orad.training import init_state, make_train_chunk

OBS, ACT = 5, 2
CONFIG = td3bc.TD3BCConfig(hidden=(16, 16), batch_size=8)


def _data(n=64, done=0.0, seed=0):
    rng = np.random.default_rng(seed)
    return Transition(
        obs=jnp.asarray(rng.normal(size=(n, OBS)), jnp.float32),
        action=jnp.asarray(rng.uniform(-1, 1, (n, ACT)), jnp.float32),
        reward=jnp.asarray(rng.normal(size=n), jnp.float32),
        next_obs=jnp.asarray(rng.normal(size=(n, OBS)), jnp.float32),
        done=jnp.full((n,), done, jnp.float32),
    )


def _q(params, obs, action, num=2):
    return CriticEnsemble(CONFIG.hidden, num=num).apply({"params": params}, obs, action)


def _pi(params, obs):
    return DeterministicActor(CONFIG.hidden, ACT).apply({"params": params}, obs)


@pytest.mark.parametrize("done", [0.0, 1.0])
def test_critic_loss_matches_the_td3_target(done):
    config = dataclasses.replace(CONFIG, policy_noise=0.0)  # no smoothing noise: the target is exact
    state = td3bc.init(config, jax.random.key(0), OBS, ACT)
    state = state.replace(actor_target=td3bc.init(config, jax.random.key(1), OBS, ACT).actor.params)
    batch = _data(8, done=done)
    target = td3bc.td_targets(config, state, batch, jax.random.key(2))
    _, metrics = td3bc.critic_step(config, state, batch, target)
    next_a = jnp.clip(_pi(state.actor_target, batch.next_obs), -1, 1)
    expected_target = batch.reward + 0.99 * (1 - done) * _q(state.critic_target, batch.next_obs, next_a).min(axis=0)
    np.testing.assert_allclose(target, expected_target, rtol=1e-5, atol=1e-6)
    expected = ((_q(state.critic.params, batch.obs, batch.action) - expected_target) ** 2).mean(axis=1).sum()
    np.testing.assert_allclose(metrics["critic_loss"], expected, rtol=1e-5)
    if done:  # a terminal never bootstraps: the target is the reward alone
        np.testing.assert_allclose(target, batch.reward)


def test_target_policy_noise_is_clipped():
    config = dataclasses.replace(CONFIG, policy_noise=100.0, noise_clip=0.5, max_action=10.0)
    state = td3bc.init(config, jax.random.key(0), OBS, ACT)
    next_obs = _data(256).next_obs
    smoothed = td3bc.smoothed_target_actions(config, state, next_obs, jax.random.key(1))
    offset = smoothed - _pi(state.actor_target, next_obs) * 10.0
    # Noise of scale 100 is clipped to +-0.5 per component: every offset sits at (almost exactly) a clip edge.
    np.testing.assert_allclose(jnp.abs(offset), 0.5, atol=1e-5)


def test_actor_loss_is_normalized_q_plus_behaviour_cloning():
    state = td3bc.init(CONFIG, jax.random.key(0), OBS, ACT)
    batch = _data(8)
    _, metrics = td3bc.actor_step(CONFIG, state, batch)
    pi = _pi(state.actor.params, batch.obs)
    q1 = _q(state.critic.params, batch.obs, pi)[0]
    expected_weight = 2.5 / jnp.abs(q1).mean()
    np.testing.assert_allclose(metrics["q_weight"], expected_weight, rtol=1e-5)
    np.testing.assert_allclose(metrics["bc_term"], ((pi - batch.action) ** 2).mean(), rtol=1e-5)
    np.testing.assert_allclose(metrics["actor_loss"], -expected_weight * q1.mean() + metrics["bc_term"], rtol=1e-5)


def test_one_update_is_two_critic_steps_then_polyak_targets():
    state = td3bc.init(CONFIG, jax.random.key(0), OBS, ACT)
    new, metrics = td3bc.update(CONFIG, state, _data())
    assert int(new.step) == 2
    expected = jax.tree.map(lambda c, t: 0.005 * c + 0.995 * t, new.critic.params, state.critic_target)
    for got, want in zip(jax.tree.leaves(new.critic_target), jax.tree.leaves(expected)):
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    assert set(metrics) == {"critic_loss", "actor_loss", "q_mean", "bc_term", "q_weight", "defense_penalty"}


def test_updates_reduce_the_critic_loss_on_a_fixed_problem():
    config = dataclasses.replace(CONFIG, batch_size=64, critic_lr=3e-3)
    data = _data(64, done=1.0)  # terminal everywhere: pure regression onto a smooth reward
    data = data.replace(reward=data.obs[:, 0] - 0.5 * data.obs[:, 1])
    state = init_state(get_algorithm("td3bc"), config, (0,), OBS, ACT)
    chunk = make_train_chunk(get_algorithm("td3bc"), config)
    state, first = chunk(state, data, 5)
    for _ in range(64):  # one compiled length (5), 320 more updates
        state, later = chunk(state, data, 5)
    assert float(later["critic_loss"][0]) < 0.2 * float(first["critic_loss"][0])


def test_scan_equals_a_python_loop_of_updates():
    algo = get_algorithm("td3bc")
    data = _data()
    state = init_state(algo, CONFIG, (3,), OBS, ACT)
    scanned, _ = make_train_chunk(algo, CONFIG)(state, data, 4)
    looped = jax.tree.map(lambda x: x[0], state)
    update = jax.jit(lambda s: td3bc.update(CONFIG, s, data))
    for _ in range(4):
        looped, _ = update(looped)
    for a, b in zip(jax.tree.leaves(scanned.actor.params), jax.tree.leaves(looped.actor.params)):
        np.testing.assert_allclose(a[0], b, rtol=1e-5, atol=1e-6)


def test_vmapped_seeds_equal_separate_runs():
    """The GPU path (many seeds in one program) gives the numbers of one run per seed."""
    algo = get_algorithm("td3bc")
    data = _data()
    chunk = make_train_chunk(algo, CONFIG)
    together, _ = chunk(init_state(algo, CONFIG, (0, 1, 2), OBS, ACT), data, 6)
    for i, seed in enumerate((0, 1, 2)):
        alone, _ = chunk(init_state(algo, CONFIG, (seed,), OBS, ACT), data, 6)
        for a, b in zip(jax.tree.leaves(together.actor.params), jax.tree.leaves(alone.actor.params)):
            np.testing.assert_allclose(a[i], b[0], rtol=1e-5, atol=1e-6)
    first = jax.tree.leaves(together.actor.params)[0]
    assert not np.allclose(first[0], first[1])  # different seeds really differ


def test_lambdas_and_seeds_vmapped_as_one_program_equal_separate_runs():
    """The GPU path for a lambda grid: members (lambda, seed) in one program, each as if trained alone."""
    import jax.numpy as jnp

    from orad.defenses import DefenseConfig, make_defense

    algo = get_algorithm("td3bc")
    data = _data()
    bounds = jnp.full((OBS,), -3.0), jnp.full((OBS,), 3.0)
    members = [(0.1, 0), (0.1, 1), (10.0, 0)]
    grid = make_train_chunk(algo, CONFIG, make_defense(DefenseConfig(kind="critic"), algo, CONFIG, *bounds))
    together, metrics = grid(init_state(algo, CONFIG, tuple(s for _, s in members), OBS, ACT), data, 4,
                             jnp.asarray([lam for lam, _ in members]))
    alone_chunks = {lam: make_train_chunk(algo, CONFIG, make_defense(DefenseConfig(kind="critic", lam=lam), algo,
                                                                     CONFIG, *bounds)) for lam in (0.1, 10.0)}
    for i, (lam, seed) in enumerate(members):
        alone, alone_metrics = alone_chunks[lam](init_state(algo, CONFIG, (seed,), OBS, ACT), data, 4)
        for a, b in zip(jax.tree.leaves(together.critic.params), jax.tree.leaves(alone.critic.params)):
            np.testing.assert_allclose(a[i], b[0], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(metrics["defense_penalty"][i], alone_metrics["defense_penalty"][0], rtol=1e-5)
    critic = jax.tree.leaves(together.critic.params)[0]
    assert not np.allclose(critic[0], critic[2], atol=1e-6)  # the lambdas really differ
