"""Freshly initialised policy files with the right layout, for node and parity tests."""
from __future__ import annotations

import os

from dynshield_ros.core import spaces
from dynshield_ros.core.config import Config
from dynshield_ros.core.sac import Agent, SACConfig


def make_policy_files(folder: str, cfg: Config, seed: int = 0, method: str = "ours", hidden=(64, 64),
                      steps: int = 0) -> str:
    os.makedirs(folder, exist_ok=True)
    sac = SACConfig(hidden=tuple(hidden))
    task = Agent(spaces.task_obs_dim(cfg), 2, sac, seed=seed)
    task.save_policy(os.path.join(folder, "task.pt"),
                     {"layout": spaces.layout(cfg, "task"), "method": method, "env": cfg.world.env, "seed": seed, "steps": steps})
    sup = Agent(spaces.supervisor_obs_dim(cfg), 2 + cfg.lidar.n_sectors, sac, seed=seed + 1)
    sup.save_policy(os.path.join(folder, "supervisor.pt"),
                    {"layout": spaces.layout(cfg, "supervisor"), "method": method, "env": cfg.world.env, "seed": seed,
                     "steps": steps})
    return folder
