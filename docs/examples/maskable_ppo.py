"""Route packets through a mavroute swarm with sb3-contrib's MaskablePPO (PPO with action masks).

    pip install torch==2.13.0          # the CPU build first, or pip may pull a CUDA build
    pip install -e '.[examples]'       # stable-baselines3 and sb3-contrib
    python docs/examples/maskable_ppo.py --nodes 10 --timesteps 20000

The agent sees what ``mavroute/Routing-v0`` shows the UAV holding the packet: for each
neighbour slot its distance, its queue and its distance to the destination. Node ids are left
out (they are labels, not features), so the learned policy is one rule for every UAV and every
flow, like a geographic routing rule learned from delays. Invalid slots (padding, dead links)
are masked, so the agent never wastes a step on them.

It trains on one swarm (``--scenario-seed``) and prints a table: the greedy masked policy and
greedy geographic forwarding (:func:`mavroute.rl.env.greedy_geographic`: the live neighbour
nearest the destination, no parameters) on the same random flows, on the training swarm
(flows drawn anew, so most were seen in training) and on ``--eval-swarms`` swarms it never saw
(the next scenario seeds), each flow's delay against Dijkstra's optimum (mavroute.optimum) on
its swarm. Numbers from a run are in docs/examples/README.md; this script writes none of its
own.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from sb3_contrib import MaskablePPO
from sb3_contrib.common.wrappers import ActionMasker

import mavroute.rl.env  # noqa: F401  (registers mavroute/Routing-v0)
from mavroute.optimum import optimal_route
from mavroute.rl.env import greedy_geographic

FEATURES = ("distance_m", "queue_packets", "to_destination_m")
SCALE = {"distance_m": 1e-3, "queue_packets": 0.1, "to_destination_m": 1e-3}
"""Features scaled to about [0, 1] (km, tens of packets): PPO's network learns faster."""


def local_features(obs: dict) -> np.ndarray:
    """The Dict observation as one flat vector of scaled per-neighbour features and a
    live-slot flag (what the policy sees)."""
    live = (obs["neighbours"] >= 0).astype(np.float32)
    parts = [obs[k] * SCALE[k] for k in FEATURES] + [live]
    return np.concatenate(parts).astype(np.float32)


class LocalFeatures(gym.ObservationWrapper):
    """The Dict observation as :func:`local_features`."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        d = env.action_space.n
        self.observation_space = spaces.Box(0.0, np.inf, shape=(d * (len(FEATURES) + 1),),
                                            dtype=np.float32)

    def observation(self, obs: dict) -> np.ndarray:
        return local_features(obs)


def make_env(nodes: int, scenario_seed: int, max_steps: int) -> gym.Env:
    env = gym.make("mavroute/Routing-v0", nodes=nodes, scenario_seed=scenario_seed,
                   max_steps=max_steps, max_degree=nodes - 1)
    return ActionMasker(LocalFeatures(env), lambda e: e.unwrapped.action_masks())


def evaluate(choose, nodes: int, scenario_seed: int, flows: int, seed: int,
             max_steps: int) -> list[float]:
    """Each of ``flows`` random flows on swarm ``scenario_seed`` routed by ``choose(obs,
    mask)`` (the raw Dict observation and the int8 mask) to an action; returns each flow's
    delay over Dijkstra's (``inf`` when not delivered). The flows depend on ``seed`` only."""
    env = gym.make("mavroute/Routing-v0", nodes=nodes, scenario_seed=scenario_seed,
                   max_steps=max_steps, max_degree=nodes - 1)  # the training env's slots
    routing = env.unwrapped
    delay = routing.topology.delay_s
    ratios = []
    obs, info = env.reset(seed=seed)
    for _ in range(flows):
        source, destination = info["source"], info["destination"]
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(choose(obs, info["action_mask"]))
            done = terminated or truncated
        ratios.append(info["delay_s"] / optimal_route(delay, source, destination).delay_s
                      if info["delivered"] else float("inf"))
        obs, info = env.reset()
    env.close()
    return ratios


def summarise(ratios: list[float]) -> dict:
    """Delivered, median delay over Dijkstra's (of the delivered), exactly optimal (%)."""
    r = np.asarray(ratios)
    ok = r[np.isfinite(r)]
    return {"flows": int(r.size), "delivered": int(ok.size),
            "median delay / Dijkstra": float(np.median(ok)) if ok.size else float("nan"),
            "optimal %": 100.0 * float(np.mean(np.isclose(r, 1.0))) if r.size else 0.0}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--nodes", type=int, default=10)
    p.add_argument("--scenario-seed", type=int, default=0)
    p.add_argument("--timesteps", type=int, default=20_000)
    p.add_argument("--eval-flows", type=int, default=100)
    p.add_argument("--eval-swarms", type=int, default=5,
                   help="unseen swarms (scenario seeds after the training one)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    torch.set_num_threads(1)        # a small network: threads cost more than they give
    max_steps = 2 * args.nodes
    env = make_env(args.nodes, args.scenario_seed, max_steps)
    model = MaskablePPO("MlpPolicy", env, seed=args.seed, n_steps=512, batch_size=128,
                        gamma=1.0, verbose=0, device="cpu")
    model.learn(total_timesteps=args.timesteps)

    def ppo(obs, mask):
        action, _ = model.predict(local_features(obs), deterministic=True,
                                  action_masks=mask.astype(bool))
        return int(action)

    def geographic(obs, mask):
        return max(greedy_geographic(obs, mask), 0)  # no live slot: any action, it ends

    swarms = {"training swarm": [args.scenario_seed],
              f"{args.eval_swarms} unseen swarms": [args.scenario_seed + 1 + k
                                                     for k in range(args.eval_swarms)]}
    result = {}
    for where, seeds in swarms.items():
        for name, choose in (("MaskablePPO", ppo), ("greedy geographic", geographic)):
            ratios = [x for s in seeds for x in evaluate(
                choose, args.nodes, s, args.eval_flows, args.seed + 1, max_steps)]
            result[(name, where)] = summarise(ratios)
    print("| policy | swarms | flows | delivered | median delay / Dijkstra | exactly optimal |")
    print("| --- | --- | --- | --- | --- | --- |")
    for (name, where), r in result.items():
        print(f"| {name} | {where} | {r['flows']} | {r['delivered']} | "
              f"{r['median delay / Dijkstra']:.2f} | {r['optimal %']:.0f} % |")
    return result


if __name__ == "__main__":
    main()
