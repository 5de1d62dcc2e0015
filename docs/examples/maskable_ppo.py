"""Route packets through a mavroute swarm with sb3-contrib's MaskablePPO (PPO with action masks).

    pip install torch==2.13.0          # the CPU build first, or pip may pull a CUDA build
    pip install -e '.[examples]'       # stable-baselines3 and sb3-contrib
    python docs/examples/maskable_ppo.py --nodes 10 --timesteps 20000

The agent sees what ``mavroute/Routing-v0`` shows the UAV holding the packet: for each
neighbour slot its distance, its queue and its distance to the destination. Node ids are left
out (they are labels, not features), so the learned policy is one rule for every UAV and every
flow, like a geographic routing rule learned from delays. Invalid slots (padding, dead links)
are masked, so the agent never wastes a step on them.

It prints, for held-out random flows, how many packets the greedy policy delivers and its
delay against Dijkstra's optimum (mavroute.optimum) on the same swarm. Numbers from a run are
in docs/examples/README.md; this script writes none of its own.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import torch
import numpy as np
from gymnasium import spaces
from sb3_contrib import MaskablePPO
from sb3_contrib.common.wrappers import ActionMasker

import mavroute.rl.env  # noqa: F401  (registers mavroute/Routing-v0)
from mavroute.optimum import optimal_route

FEATURES = ("distance_m", "queue_packets", "to_destination_m")
SCALE = {"distance_m": 1e-3, "queue_packets": 0.1, "to_destination_m": 1e-3}
"""Features scaled to about [0, 1] (km, tens of packets): PPO's network learns faster."""


class LocalFeatures(gym.ObservationWrapper):
    """The Dict observation as one flat Box of scaled per-neighbour features, plus the mask."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        d = env.action_space.n
        self.observation_space = spaces.Box(0.0, np.inf, shape=(d * (len(FEATURES) + 1),),
                                            dtype=np.float32)

    def observation(self, obs: dict) -> np.ndarray:
        live = (obs["neighbours"] >= 0).astype(np.float32)
        parts = [obs[k] * SCALE[k] for k in FEATURES] + [live]
        return np.concatenate(parts).astype(np.float32)


def make_env(nodes: int, scenario_seed: int, max_steps: int) -> gym.Env:
    env = gym.make("mavroute/Routing-v0", nodes=nodes, scenario_seed=scenario_seed,
                   max_steps=max_steps)
    return ActionMasker(LocalFeatures(env), lambda e: e.unwrapped.action_masks())


def evaluate(model, env: gym.Env, flows: int, seed: int) -> dict:
    """Greedy (deterministic, masked) episodes on ``flows`` random flows vs Dijkstra."""
    routing = env.unwrapped
    delay = routing.topology.delay_s
    delivered, ratios = 0, []
    obs, info = env.reset(seed=seed)
    for _ in range(flows):
        source, destination = info["source"], info["destination"]
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True,
                                      action_masks=routing.action_masks())
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        if info["delivered"]:
            delivered += 1
            ratios.append(info["delay_s"] / optimal_route(delay, source, destination).delay_s)
        obs, info = env.reset()
    return {"flows": flows, "delivered": delivered,
            "median delay / Dijkstra": float(np.median(ratios)) if ratios else float("nan"),
            "optimal %": 100.0 * float(np.mean(np.isclose(ratios, 1.0))) if ratios else 0.0}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--nodes", type=int, default=10)
    p.add_argument("--scenario-seed", type=int, default=0)
    p.add_argument("--timesteps", type=int, default=20_000)
    p.add_argument("--eval-flows", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)        # a small network: threads cost more than they give
    env = make_env(args.nodes, args.scenario_seed, max_steps=2 * args.nodes)
    model = MaskablePPO("MlpPolicy", env, seed=args.seed, n_steps=512, batch_size=128,
                        gamma=1.0, verbose=0, device="cpu")
    model.learn(total_timesteps=args.timesteps)
    result = evaluate(model, make_env(args.nodes, args.scenario_seed, 2 * args.nodes),
                      args.eval_flows, seed=args.seed + 1)
    print(result)
    return result


if __name__ == "__main__":
    main()
