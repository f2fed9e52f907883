"""The robust critic tests' margins at other Q_R fit lengths (tests/test_attacks.py: `examined` and the smoothness
test): per length, the relative TD error's last chunk over its first (bound 0.2) and the smoothed / plain worst
action gap (bound 0.8), on the session fixtures' dataset and 2000-step run, built here.
   .venv/bin/python benchmarks/qr_test_margins.py 1500 1000"""
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
import jax  # noqa: E402

import orad  # noqa: E402
from orad.data import builder  # noqa: E402
from orad.robust_critic import RobustCriticConfig, collect, fit, robust_q  # noqa: E402
from test_attacks import _seed0_fit, _worst_action_gap  # noqa: E402

root = Path(tempfile.mkdtemp())
data = builder.build("hopper-medium", root / "hopper-small.hdf5", transitions=6000)
orad.train(orad.TrainConfig(dataset=str(data), steps=2000, seeds=(0, 1), log_every=500, checkpoint_every=1000,
                            eval_every=1000, eval_episodes=2), root / "td3bc", progress=False, log=lambda _: None)
policy = orad.load_policy(root / "td3bc")
for steps in map(int, sys.argv[1:]):
    start = time.time()
    config = RobustCriticConfig(transitions=2000, episodes=4, fit_steps=steps)
    buffers = collect(policy, config, seed=0)
    fitted = fit(policy, buffers, config, seed=0)
    q, obs, action = robust_q(config), buffers.obs[0][:512], buffers.action[0][:512]
    smoothed = _worst_action_gap(q, jax.tree.map(lambda p: p[0], fitted.params), obs, action, config.action_eps,
                                 jax.random.key(7))
    plain = _worst_action_gap(q, _seed0_fit(policy, buffers, dataclasses.replace(config, smoothing=0.0)), obs,
                              action, config.action_eps, jax.random.key(7))
    print(steps, "relative TD error last/first", (fitted.relative_td_error[:, -1] / fitted.relative_td_error[:, 0]).round(3),
          f"gap smoothed/plain {smoothed / plain:.3f}", f"{time.time() - start:.0f} s", flush=True)
