"""Replay buffer: preallocated numpy storage, O(1) insert, uniform sampling without Python loops.

One buffer per agent (DESIGN §6). Each row holds obs ‖ act ‖ next_obs ‖ reward ‖ cost ‖
terminated ‖ truncated in one float32 array, so a batch is a single fancy-index gather; the
columns are exposed as views of that array. On the CPU the array is numpy; on another device
(a GPU) it is a torch tensor there, so that batches never cross to it.
"""
from __future__ import annotations

import numpy as np
import torch


class ReplayBuffer:
    """Ring buffer of transitions (s, a, r, s', terminated, truncated, cost).

    `terminated` (e.g. a collision) stops bootstrapping in the TD target; `truncated` (time limit,
    stuck) is stored only for bookkeeping: the update bootstraps through it.
    Memory: capacity · (2·obs_dim + act_dim + 4) · 4 bytes, on `device`. The sampling RNG is numpy
    on the CPU whatever the device, so a seed samples the same rows everywhere.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, seed: int = 0,
                 device: str | torch.device = "cpu"):
        if capacity < 1:
            raise ValueError(f"ReplayBuffer capacity={capacity}: expected >= 1")
        self.capacity, self.obs_dim, self.act_dim = int(capacity), int(obs_dim), int(act_dim)
        self.device = torch.device(device)
        self._host = self.device.type == "cpu"
        o, a = self.obs_dim, self.act_dim
        shape = (self.capacity, 2 * o + a + 4)
        self._data = np.zeros(shape, dtype=np.float32) if self._host else \
            torch.zeros(shape, dtype=torch.float32, device=self.device)
        self._row = np.zeros(shape[1], dtype=np.float32)  # a transition as built on the host
        self._cols = {  # name -> column slice of a row
            "obs": slice(0, o), "act": slice(o, o + a), "next_obs": slice(o + a, 2 * o + a),
            "reward": 2 * o + a, "cost": 2 * o + a + 1,
            "terminated": 2 * o + a + 2, "truncated": 2 * o + a + 3,
        }
        self.obs = self._data[:, self._cols["obs"]]
        self.act = self._data[:, self._cols["act"]]
        self.next_obs = self._data[:, self._cols["next_obs"]]
        self.rng = np.random.default_rng(seed)
        self.pos = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs, act, reward: float, next_obs, terminated: bool, truncated: bool,
            cost: float = 0.0, copies: int = 1) -> None:
        """Store one transition `copies` times (the supervisor stores collisions 3×, paper §4)."""
        o, a = self.obs_dim, self.act_dim
        row = self._row
        row[:o] = obs
        row[o:o + a] = act
        row[o + a:2 * o + a] = next_obs
        row[2 * o + a:] = (reward, cost, float(terminated), float(truncated))
        for _ in range(int(copies)):
            if self._host:
                self._data[self.pos] = row
            else:  # one copy to the device per stored row
                self._data[self.pos].copy_(torch.from_numpy(row))
            self.pos = (self.pos + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        """Uniform batch with replacement: obs (B, obs_dim), act (B, act_dim), next_obs,
        reward, cost, terminated, truncated (B,), all float32 tensors on the buffer's device (views
        of one gather)."""
        if self.size == 0:
            raise ValueError("ReplayBuffer.sample: the buffer is empty")
        index = self.rng.integers(0, self.size, size=batch_size)
        rows = torch.from_numpy(self._data[index]) if self._host else \
            self._data[torch.from_numpy(index).to(self.device)]
        return {name: rows[:, col] for name, col in self._cols.items()}

    def state_dict(self) -> dict:
        """Filled rows (on the CPU), write position and RNG state; loadable with
        torch.load(weights_only=True) and into a buffer on any device."""
        rows = torch.from_numpy(self._data[:self.size].copy()) if self._host else self._data[:self.size].cpu()
        return {"capacity": self.capacity, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
                "data": rows, "pos": self.pos,
                "size": self.size, "rng": self.rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        for key in ("capacity", "obs_dim", "act_dim"):
            if state[key] != getattr(self, key):
                raise ValueError(f"ReplayBuffer.load_state_dict: {key} is {state[key]}; "
                                 f"this buffer has {getattr(self, key)}")
        self.size, self.pos = int(state["size"]), int(state["pos"])
        self._data[:self.size] = state["data"].numpy() if self._host else state["data"].to(self.device)
        self._data[self.size:] = 0.0
        self.rng.bit_generator.state = state["rng"]
