"""Policies from other libraries: ONNX files run in JAX (d3rlpy's and torch's exports, committed fixtures made by
tests/data/onnx/make_onnx_fixtures.py), JAX and numpy callables, the threat models, and every bad input
refused with a clear error."""

from __future__ import annotations

import json
import pickle
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import onnx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from onnx import TensorProto, helper, numpy_helper

from orad import cli, external_policy, onnx_model
from orad.attacks import AttackConfig, make_attack
from orad.envs import get_env
from orad.errors import OradError
from orad.evaluation import evaluate

FIXTURES = Path(__file__).parent / "data" / "onnx"
D3RLPY = FIXTURES / "d3rlpy_td3bc_hopper.onnx"
CORL_ACTOR, CORL_CRITIC = FIXTURES / "corl_actor_hopper.onnx", FIXTURES / "corl_critic_hopper.onnx"
CORL_STATS = FIXTURES / "corl_obs_stats_hopper.json"
SMALL_QR = ["--rc-transitions", "1000", "--rc-episodes", "2", "--rc-fit-steps", "200"]


@pytest.fixture(scope="module")
def stats():
    return external_policy.observation_stats(get_env("hopper"), dataset="hopper-standin")


@pytest.mark.parametrize("path, inputs", [(D3RLPY, (11,)), (CORL_ACTOR, (11,)), (CORL_CRITIC, (11, 3))])
def test_onnx_in_jax_equals_onnxruntime_on_1000_observations(path, inputs, stats):
    import onnxruntime

    rng = np.random.default_rng(1)
    batches = [stats.probe] + ([rng.uniform(-1, 1, (len(stats.probe), 3)).astype(np.float32)] if len(inputs) > 1 else [])
    assert len(stats.probe) == 1000
    model = onnx_model.load(path, inputs, 3 if len(inputs) == 1 else 1)
    ours = np.asarray(jax.jit(model.fn)(*map(jnp.asarray, batches)))
    session = onnxruntime.InferenceSession(str(path))
    names = [i.name for i in session.get_inputs()]
    if session.get_inputs()[0].shape[0] == 1:  # d3rlpy's export: batch fixed at 1
        reference = np.concatenate([session.run(None, dict(zip(names, [b[i:i + 1] for b in batches])))[0]
                                    for i in range(len(batches[0]))])
    else:
        reference = session.run(None, dict(zip(names, batches)))[0]
    assert ours.shape == reference.reshape(len(batches[0]), -1).shape
    np.testing.assert_allclose(ours, reference.reshape(ours.shape), atol=1e-5, rtol=0)
    assert np.abs(reference).max() > 1e-2  # a network that does something, not zeros


def test_pgd_differentiates_through_onnx_and_stays_in_the_ball(stats):
    """The critic attack on the CORL-style actor and critic lowers Q below what random noise of the same ball
    does, and the perturbation is within eps (normalized units) everywhere."""
    policy = external_policy.from_onnx(CORL_ACTOR, "hopper", external_policy.observation_stats(
        get_env("hopper"), stats_file=CORL_STATS), CORL_CRITIC, policy_input="normalized")
    obs = jnp.asarray(policy.normalize(stats.probe[:256]))
    model = policy.attack_model()
    config = AttackConfig(eps=0.1, steps=10, step_size=0.02, clip_to_data_range=False)
    params = {"actor": None, "critic": None}
    q_after = lambda s: model.q(None, obs, model.actor(None, s)).mean()  # noqa: E731
    attacked = make_attack("critic", model, config)(params, obs, jax.random.key(0))
    noisy = make_attack("random_uniform", model, config)(params, obs, jax.random.key(0))
    assert float(jnp.abs(attacked - obs).max()) <= 0.1 + 1e-6
    assert float(q_after(attacked)) < float(q_after(noisy)) < float(q_after(obs)) + 0.5


def test_orad_attack_on_a_d3rlpy_onnx_policy(tmp_path, capsys):
    out = tmp_path / "att"
    args = ["attack", "--policy", str(D3RLPY), "--env", "hopper", "--dataset", "hopper-standin", "--attacks",
            "clean,random,actor,robust_critic,zero_order_actor", "--eps", "0.05,0.1", "--episodes", "2",
            "--out", str(out), "--quiet", *SMALL_QR]
    assert cli.main(args) == 0
    table = capsys.readouterr().out
    for name in ("clean", "random", "actor", "robust_critic", "zero_order_actor"):
        assert f" {name} " in table, table
    assert cli.main([*args, "--json"]) == 0  # the second run reuses the cached Q_R
    report = json.loads(capsys.readouterr().out)
    assert len(report["results"]) == 9 and report["threat_model"] == "linf"
    assert report["policy_identity"] and report["observation_stats"] == "dataset hopper-standin"
    assert all(r["max_perturbation"] <= r["eps"] + 1e-5 for r in report["results"])
    assert len(list((out / "robust_critic").glob("*.msgpack"))) == 1
    # another policy into the same folder is refused (its Q_R would be stale)
    assert cli.main(["attack", "--policy", str(CORL_ACTOR), "--env", "hopper", "--dataset", "hopper-standin",
                     "--out", str(out), "--attacks", "clean"]) == 2
    assert "holds the attacks of another policy" in capsys.readouterr().err


def test_a_policy_without_critic_refuses_the_critic_attacks(tmp_path, capsys):
    for attack in ("critic", "zero_order_critic"):
        assert cli.main(["attack", "--policy", str(D3RLPY), "--env", "hopper", "--dataset", "hopper-standin",
                         "--attacks", f"clean,{attack}", "--out", str(tmp_path / attack)]) == 2
        assert "needs the policy's critic" in capsys.readouterr().err


def test_black_box_callable_matches_its_jax_twin_and_gets_only_gradient_free_attacks(tmp_path, stats):
    import orad

    weights = np.random.default_rng(0).standard_normal((11, 3)).astype(np.float32) * 0.3

    def numpy_policy(obs):
        return np.tanh(obs @ weights)

    def jax_policy(obs):
        return jnp.tanh(obs @ weights)

    common = dict(dataset="hopper-standin", attacks="clean,random,zero_order_actor", eps=0.05, episodes=2)
    box = orad.attack_policy(numpy_policy, "hopper", black_box=True, out=tmp_path / "box", **common)
    twin = orad.attack_policy(jax_policy, "hopper", out=tmp_path / "twin", **common)
    for a, b in zip(box["results"], twin["results"]):
        assert a["attack"] == b["attack"]
        np.testing.assert_allclose(a["returns"], b["returns"], rtol=1e-4)
    with pytest.raises(OradError, match="black box"):
        orad.attack_policy(numpy_policy, "hopper", black_box=True, dataset="hopper-standin", attacks="actor",
                           out=tmp_path / "box")


def _identity_policy(stats):
    """Actions = the first three raw observation dimensions: the policy reveals the perturbation it sees."""
    return external_policy.from_functions(lambda obs: obs[..., :3], "hopper", stats, title="identity")


@pytest.mark.parametrize("threat_model", ["linf", "linf_raw"])
def test_threat_models_reach_their_known_worst_case(threat_model, stats):
    """For a = s[:3] (raw), the actor attack's worst case moves each of those dimensions by the ball's radius:
    eps * std in raw units under linf, eps under linf_raw (PGD reaches the corner; no range clip)."""
    policy = _identity_policy(stats)
    from orad.evaluation import attacked_actor

    config = AttackConfig(eps=0.05, clip_to_data_range=False, threat_model=threat_model)
    obs = stats.probe[None, :32]
    clean, _ = attacked_actor(policy, "clean", config)(obs, 0)
    attacked, deviation = attacked_actor(policy, "actor", config)(obs, 0)
    radius = 0.05 * stats.std[:3] if threat_model == "linf" else np.full(3, 0.05)
    np.testing.assert_allclose(np.abs(attacked - clean)[0], np.broadcast_to(radius, (32, 3)), rtol=1e-3, atol=1e-6)
    assert deviation <= 0.05 + 1e-6


def test_gaussian_raw_noise_has_its_raw_scale_and_runs_only_the_random_attack(stats):
    from orad.evaluation import attacked_actor

    policy = _identity_policy(stats)
    config = AttackConfig(eps=0.1, threat_model="gaussian_raw")
    obs = np.broadcast_to(stats.probe[:1], (1, 4000, 11)).copy()
    clean, _ = attacked_actor(policy, "clean", config)(obs, 0)
    noisy, _ = attacked_actor(policy, "random", config)(obs, 0)
    assert abs(float((noisy - clean).std()) - 0.1) < 0.005  # raw units, not 0.1 * std
    with pytest.raises(OradError, match="random attack only"):
        attacked_actor(policy, "actor", config)
    result = evaluate(policy, episodes=1, max_steps=20, attack="random", attack_config=config)
    assert result.summary()["threat_model"] == "gaussian_raw"


# ---- bad inputs: each a clear error and exit 2 --------------------------------------------------------

def _onnx_file(path: Path, nodes, inputs, outputs, initializers=()) -> Path:
    graph = helper.make_graph(nodes, "g", inputs, outputs, list(initializers))
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)
    return path


def _vec(name, size):
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, ["batch", size])


def _bad_files(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    nan = numpy_helper.from_array(np.full((11, 3), np.nan, np.float32), "W")
    weights = numpy_helper.from_array(np.ones((11, 3), np.float32), "W")
    zipped = tmp_path / "model.zip"
    with zipfile.ZipFile(zipped, "w") as archive:
        archive.writestr("archive/data.pkl", pickle.dumps({"w": 1}))
    (tmp_path / "raw.onnx").write_bytes(pickle.dumps({"state_dict": {}}))
    (tmp_path / "text.onnx").write_text("this is not a model\n")
    (tmp_path / "policy.pt").write_bytes(b"anything")
    return {
        "wrong input size": (_onnx_file(tmp_path / "wide.onnx", [helper.make_node("MatMul", ["x", "W"], ["y"])],
                                        [_vec("x", 17)], [_vec("y", 3)],
                                        [numpy_helper.from_array(np.ones((17, 3), np.float32), "W")]),
                             "expected [batch x 11]"),
        "unsupported operator": (_onnx_file(tmp_path / "hardmax.onnx", [helper.make_node("MatMul", ["x", "W"], ["h"]),
                                                                       helper.make_node("Hardmax", ["h"], ["y"],
                                                                                        name="pick")],
                                            [_vec("x", 11)], [_vec("y", 3)], [weights]),
                                 "operator 'Hardmax' (node pick) is not supported"),
        "NaN outputs": (_onnx_file(tmp_path / "nan.onnx", [helper.make_node("MatMul", ["x", "W"], ["y"])],
                                   [_vec("x", 11)], [_vec("y", 3)], [nan]), "NaN or infinite"),
        "torch pickle by suffix": (tmp_path / "policy.pt", "orad never unpickles"),
        "zipped pickle": (zipped, "orad never unpickles"),
        "raw pickle stream": (tmp_path / "raw.onnx", "orad never unpickles"),
        "not ONNX": (tmp_path / "text.onnx", "not an ONNX model"),
        "missing": (tmp_path / "none.onnx", "no such file"),
    }


def test_bad_policy_files_are_refused_with_a_clear_error(tmp_path, capsys):
    for case, (path, message) in _bad_files(tmp_path).items():
        code = cli.main(["attack", "--policy", str(path), "--env", "hopper", "--dataset", "hopper-standin",
                         "--attacks", "clean", "--out", str(tmp_path / "out")])
        err = capsys.readouterr().err
        assert code == 2 and err.startswith("orad: error:") and message in err, (case, err)


@pytest.mark.parametrize("args, message", [
    (["--policy", str(D3RLPY), "--dataset", "hopper-standin"], "--policy needs --env"),
    (["--policy", str(D3RLPY), "--env", "hopper"], "--dataset NAME_OR_PATH or --obs-stats"),
    (["--policy", str(D3RLPY), "--env", "halfcheetah", "--obs-stats", str(CORL_STATS)], "mean has 11 values"),
    (["--policy", str(CORL_ACTOR), "--env", "hopper", "--obs-stats", str(CORL_STATS), "--critic", str(D3RLPY)],
     "expected [batch x 14]"),
    ([], "give a RUN_DIR"),
])
def test_bad_attack_options(args, message, tmp_path, capsys):
    assert cli.main(["attack", *args, "--attacks", "clean", "--out", str(tmp_path / "o")]) == 2
    assert message in capsys.readouterr().err


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=400))
def test_arbitrary_bytes_never_crash_the_loader(tmp_path, data):
    path = tmp_path / "fuzz.onnx"
    path.write_bytes(data)
    with pytest.raises(OradError):
        onnx_model.load(path, (11,), 3)


def test_nan_actions_during_a_rollout_stop_the_evaluation(stats):
    """A policy that is finite on the probe but NaN on states the rollout meets: an error, no scores."""
    import dataclasses

    from orad.errors import PolicyError

    height = float(np.median(stats.probe[:, 0]))

    def fragile(obs):  # NaN below the probe's median height: never on the (filtered) probe, soon in a rollout
        return jnp.where(obs[..., :1] < height, jnp.nan, jnp.tanh(obs[..., :3]))

    probe = stats.probe[stats.probe[:, 0] >= height]
    policy = external_policy.from_functions(fragile, "hopper", dataclasses.replace(stats, probe=probe),
                                            title="fragile")
    with pytest.raises(PolicyError, match="NaN or infinite at step"):
        evaluate(policy, episodes=1)
