"""Make the ONNX test fixtures: policies trained outside orad, exported the way their libraries export them.

Run inside the d3rlpy peer environment (`make peer-venv`), on an orad dataset written as .npz:

    .venv/bin/python -c "from orad.data import load_dataset; from orad.data.npz import write; \
        write('runs/onnx/hopper-standin.npz', load_dataset('hopper-standin')[0])"
    .venv-d3rlpy/bin/python tests/data/onnx/make_onnx_fixtures.py --data runs/onnx/hopper-standin.npz \
        --out tests/data/onnx

Writes
    d3rlpy_td3bc_hopper.onnx      d3rlpy 2.8.1 TD3+BC (StandardObservationScaler), `algo.save_policy(...)`:
                                  raw observations in (the scaler is inside), actions out; batch fixed at 1
    corl_actor_hopper.onnx        a CORL-style TD3+BC actor (Linear-ReLU-Linear-ReLU-Linear-Tanh, times
                                  max_action), `torch.onnx.export`: *normalized* observations in (CORL
                                  normalizes outside the network and saves no statistics)
    corl_critic_hopper.onnx       its critic Q(s, a) (CORL's concat-then-MLP): two inputs, normalized obs
                                  and action, output (B, 1)
    corl_obs_stats_hopper.json    the mean/std CORL normalized with (the `orad attack --obs-stats` format)
Both CORL-style networks are fitted briefly by behaviour cloning / TD on the data (a few hundred steps), so
the fixtures act like policies rather than random networks; they are test inputs, not results.
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help=".npz with observations, actions, rewards, terminals, timeouts")
    parser.add_argument("--out", required=True, help="folder for the .onnx files")
    parser.add_argument("--steps", type=int, default=2000, help="d3rlpy TD3+BC gradient steps")
    parser.add_argument("--name", default="hopper", help="suffix of the file names")
    parser.add_argument("--only-d3rlpy", action="store_true", help="write only the d3rlpy policy")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    import d3rlpy
    import torch

    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = np.load(args.data)
    obs, actions = data["observations"].astype(np.float32), data["actions"].astype(np.float32)

    # d3rlpy: TD3+BC as its reproduction script configures it for D4RL (standardized observations).
    dataset = d3rlpy.dataset.MDPDataset(observations=obs, actions=actions, rewards=data["rewards"],
                                        terminals=data["terminals"].astype(np.float32),
                                        timeouts=data["timeouts"].astype(np.float32))
    config = d3rlpy.algos.TD3PlusBCConfig(batch_size=256, actor_learning_rate=3e-4, critic_learning_rate=3e-4,
                                          alpha=2.5, update_actor_interval=2,
                                          observation_scaler=d3rlpy.preprocessing.StandardObservationScaler())
    algo = config.create(device="cpu:0")
    d3rlpy.seed(args.seed)
    algo.fit(dataset, n_steps=args.steps, n_steps_per_epoch=args.steps, show_progress=False,
             logger_adapter=d3rlpy.logging.NoopAdapterFactory(), save_interval=10**9)
    # d3rlpy 2.8.1 passes a traced function to torch.onnx.export, which torch >= 2.9's default (dynamo) exporter
    # rejects ("Expected `mod` to be an instance of `torch.nn.Module`"); the TorchScript exporter takes it.
    export = torch.onnx.export
    torch.onnx.export = functools.partial(export, dynamo=False)
    algo.save_policy(str(out / f"d3rlpy_td3bc_{args.name}.onnx"))
    torch.onnx.export = export
    print(f"wrote {out / f'd3rlpy_td3bc_{args.name}.onnx'} ({args.steps} steps)")
    if args.only_d3rlpy:
        return

    # CORL-style actor and critic on normalized observations (CORL: std + 1e-3).
    mean, std = obs.mean(0), obs.std(0) + 1e-3
    norm = torch.as_tensor((obs - mean) / std)
    act = torch.as_tensor(actions)
    obs_dim, act_dim = obs.shape[1], actions.shape[1]

    class Actor(torch.nn.Module):
        def __init__(self, max_action: float = 1.0):
            super().__init__()
            self.net = torch.nn.Sequential(torch.nn.Linear(obs_dim, 256), torch.nn.ReLU(), torch.nn.Linear(256, 256),
                                           torch.nn.ReLU(), torch.nn.Linear(256, act_dim), torch.nn.Tanh())
            self.max_action = max_action

        def forward(self, state):
            return self.max_action * self.net(state)

    class Critic(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.net = torch.nn.Sequential(torch.nn.Linear(obs_dim + act_dim, 256), torch.nn.ReLU(),
                                           torch.nn.Linear(256, 256), torch.nn.ReLU(), torch.nn.Linear(256, 1))

        def forward(self, state, action):
            return self.net(torch.cat([state, action], 1))

    actor, critic = Actor(), Critic()
    actor_opt, critic_opt = torch.optim.Adam(actor.parameters(), 1e-3), torch.optim.Adam(critic.parameters(), 1e-3)
    rewards = torch.as_tensor(data["rewards"].astype(np.float32))
    for _ in range(500):  # behaviour cloning for the actor, a rough Monte-Carlo-free fit of r for the critic
        idx = torch.randint(0, len(norm), (256,))
        actor_opt.zero_grad()
        ((actor(norm[idx]) - act[idx]) ** 2).mean().backward()
        actor_opt.step()
        critic_opt.zero_grad()
        ((critic(norm[idx], act[idx]).squeeze(1) - rewards[idx]) ** 2).mean().backward()
        critic_opt.step()
    actor.eval(), critic.eval()
    example_obs, example_act = norm[:4], act[:4]
    torch.onnx.export(actor, (example_obs,), str(out / f"corl_actor_{args.name}.onnx"), input_names=["state"],
                      output_names=["action"], dynamic_axes={"state": {0: "batch"}, "action": {0: "batch"}},
                      dynamo=False)
    torch.onnx.export(critic, (example_obs, example_act), str(out / f"corl_critic_{args.name}.onnx"),
                      input_names=["state", "action"], output_names=["q"],
                      dynamic_axes={"state": {0: "batch"}, "action": {0: "batch"}, "q": {0: "batch"}}, dynamo=False)
    (out / f"corl_obs_stats_{args.name}.json").write_text(json.dumps({"mean": mean.tolist(), "std": std.tolist()}))
    print(f"wrote {out / f'corl_actor_{args.name}.onnx'}, {out / f'corl_critic_{args.name}.onnx'}")


if __name__ == "__main__":
    main()
