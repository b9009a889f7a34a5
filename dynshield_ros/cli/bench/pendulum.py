"""`dynshield bench pendulum`: core.sac.Agent on Gymnasium's Pendulum-v1, several seeds.

Reports, per seed, the mean return of the last 10 training episodes after `--steps` env steps
(well-tuned SAC: about −150 to −200 after 20,000). Hyperparameters: SACConfig defaults except
lr = 1e-3 (RL-Zoo's Pendulum setting); one gradient step per env step after `--random-steps`
uniform random actions. Needs `gymnasium` (a bench/test extra). Last printed line: one JSON object.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import numpy as np
import torch

from dynshield_ros.cli import json_line
from dynshield_ros.cli.bench import run_record
from dynshield_ros.core.replay import ReplayBuffer
from dynshield_ros.core.sac import Agent, SACConfig


def train_seed(seed: int, steps: int, random_steps: int, lr: float, threads: int, log_every: int) -> dict:
    import gymnasium as gym  # noqa: PLC0415 - optional dependency, only this bench needs it

    torch.set_num_threads(threads)
    env = gym.make("Pendulum-v1")
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    max_action = float(env.action_space.high[0])  # the agent acts in [-1, 1]
    cfg = SACConfig(lr=lr)
    agent = Agent(obs_dim, act_dim, cfg, seed=seed)
    buf = ReplayBuffer(steps, obs_dim, act_dim, seed=seed)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    ret, returns, t0 = 0.0, [], time.perf_counter()
    for t in range(steps):
        a = rng.uniform(-1, 1, act_dim).astype(np.float32) if t < random_steps else agent.act(obs)
        nxt, r, terminated, truncated, _ = env.step(a * max_action)
        buf.add(obs, a, float(r), nxt, terminated, truncated)
        ret, obs = ret + float(r), nxt
        if t >= random_steps:
            agent.update(buf, 1)
        if terminated or truncated:
            returns.append(ret)
            if log_every and len(returns) % log_every == 0:
                print(f"seed {seed} step {t + 1} episode {len(returns)} return {ret:.1f} "
                      f"(last 10: {np.mean(returns[-10:]):.1f}) {time.perf_counter() - t0:.0f} s", flush=True)
            obs, _ = env.reset()
            ret = 0.0
    return {"seed": seed, "episodes": len(returns), "last10_mean_return": round(float(np.mean(returns[-10:])), 1),
            "returns": [round(x, 1) for x in returns], "seconds": round(time.perf_counter() - t0, 1)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dynshield bench pendulum", description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--first-seed", type=int, default=0, help="seeds are first-seed .. first-seed + seeds - 1")
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--random-steps", type=int, default=1000, help="uniform random actions before learning")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--threads", type=int, default=1, help="torch threads per seed")
    p.add_argument("--jobs", type=int, default=1, help="seeds trained in parallel processes")
    p.add_argument("--log-every", type=int, default=10, help="print every this many episodes (0: never)")
    args = p.parse_args(argv)
    work = [(s, args.steps, args.random_steps, args.lr, args.threads, args.log_every) for s in range(args.first_seed, args.first_seed + args.seeds)]
    t0 = time.perf_counter()
    if args.jobs > 1:
        with mp.get_context("spawn").Pool(args.jobs) as pool:
            runs = pool.starmap(train_seed, work)
    else:
        runs = [train_seed(*w) for w in work]
    finals = [r["last10_mean_return"] for r in runs]
    print(json_line({"bench": "pendulum", **run_record(), "env": "Pendulum-v1", "steps": args.steps, "lr": args.lr,
                      "random_steps": args.random_steps, "last10_mean_return_per_seed": finals,
                      "mean": round(float(np.mean(finals)), 1), "seconds": round(time.perf_counter() - t0, 1),
                      "runs": runs}))
    return 0
