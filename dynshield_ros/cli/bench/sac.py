"""`dynshield bench sac`: gradient steps per second of `core.sac.Agent` next to a plain update.

The plain update (`PlainSAC`) is CleanRL's `sac_continuous_action.py` update with policy and target
frequency 1: separate nn.Linear critics, default Adam, a Python loop for the Polyak average, and
`alpha = log_alpha.exp().item()` every step. It uses the same log-probability formula as the agent,
and α's loss reuses the actor-loss sample (as softlearning and SB3 do; CleanRL draws a fresh one),
so that it computes exactly the maths of `Agent._gradient_step`: `test/test_sac.py` uses it as the
reference for losses, gradients and parameters. Both are measured in the same run on the same
replay buffer. Last printed line: one JSON object.
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dynshield_ros.cli import json_line
from dynshield_ros.cli.bench import run_record
from dynshield_ros.core.replay import ReplayBuffer
from dynshield_ros.core.sac import Agent, SACConfig


class SoftQNetwork(nn.Module):
    def __init__(self, in_dim: int, hidden: tuple):
        super().__init__()
        sizes = (in_dim, *hidden, 1)
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(sizes[:-1], sizes[1:]))

    def forward(self, obs, act):
        x = torch.cat([obs, act], 1)
        for layer in self.layers[:-1]:
            x = F.relu(layer(x))
        return self.layers[-1](x).squeeze(-1)


class PlainActor(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple, log_std_min: float, log_std_max: float):
        super().__init__()
        sizes = (obs_dim, *hidden)
        self.layers = nn.ModuleList(nn.Linear(i, o) for i, o in zip(sizes[:-1], sizes[1:]))
        self.fc_mean = nn.Linear(sizes[-1], act_dim)
        self.fc_logstd = nn.Linear(sizes[-1], act_dim)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max

    def get_action(self, obs, eps):
        x = obs
        for layer in self.layers:
            x = F.relu(layer(x))
        mean = self.fc_mean(x)
        log_std = torch.tanh(self.fc_logstd(x))
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (log_std + 1)
        u = mean + log_std.exp() * eps
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2.0 * math.pi)).sum(-1)
        log_prob = log_prob - (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
        return torch.tanh(u), log_prob


class PlainSAC:
    """The straightforward update; `from_agent` copies an Agent's weights into it."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig):
        self.cfg = cfg
        self.constrained = cfg.variant != "sac"
        self.actor = PlainActor(obs_dim, act_dim, cfg.hidden, cfg.log_std_min, cfg.log_std_max)
        n = 3 if self.constrained else 2
        self.qfs = [SoftQNetwork(obs_dim + act_dim, cfg.hidden) for _ in range(n)]
        self.qf_targets = [SoftQNetwork(obs_dim + act_dim, cfg.hidden) for _ in range(n)]
        for q, qt in zip(self.qfs, self.qf_targets):
            qt.load_state_dict(q.state_dict())
        self.q_params = [p for q in self.qfs for p in q.parameters()]
        self.q_optimizer = torch.optim.Adam(self.q_params, lr=cfg.critic_lr or cfg.lr)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), requires_grad=True)
        self.a_optimizer = torch.optim.Adam([self.log_alpha], lr=cfg.lr)
        self.alpha = self.log_alpha.exp().item()
        self.target_entropy = float(-act_dim if cfg.target_entropy is None else cfg.target_entropy)
        self.lagrange = float(cfg.lambda_init)
        self.grads: dict = {}

    @classmethod
    def from_agent(cls, agent: Agent) -> "PlainSAC":
        plain = cls(agent.obs_dim, agent.act_dim, agent.cfg)
        a = agent.act_dim
        with torch.no_grad():
            linears = [m for m in agent.actor.trunk if isinstance(m, nn.Linear)]
            for dst, src in zip(plain.actor.layers, linears):
                dst.weight.copy_(src.weight)
                dst.bias.copy_(src.bias)
            plain.actor.fc_mean.weight.copy_(agent.actor.head.weight[:a])
            plain.actor.fc_mean.bias.copy_(agent.actor.head.bias[:a])
            plain.actor.fc_logstd.weight.copy_(agent.actor.head.weight[a:])
            plain.actor.fc_logstd.bias.copy_(agent.actor.head.bias[a:])
            for nets, ens in ((plain.qfs, agent.critic), (plain.qf_targets, agent.critic_target)):
                for k, q in enumerate(nets):
                    for layer, (w, b) in zip(q.layers, ens.member_linears(k)):
                        layer.weight.copy_(w)
                        layer.bias.copy_(b)
            plain.log_alpha.copy_(agent.log_alpha)
        plain.alpha = plain.log_alpha.exp().item()
        plain.lagrange = agent.lambda_
        return plain

    def step(self, data: dict, eps: torch.Tensor) -> dict:
        cfg = self.cfg
        with torch.no_grad():
            next_a, next_log_pi = self.actor.get_action(data["next_obs"], eps[0])
            qf1_next_target = self.qf_targets[0](data["next_obs"], next_a)
            qf2_next_target = self.qf_targets[1](data["next_obs"], next_a)
            min_qf_next_target = torch.min(qf1_next_target, qf2_next_target) - self.alpha * next_log_pi
            next_q_value = data["reward"] + (1 - data["terminated"]) * cfg.gamma * min_qf_next_target
            if self.constrained:
                next_qc_value = data["cost"] + (1 - data["terminated"]) * cfg.gamma * self.qf_targets[2](data["next_obs"], next_a)
        qf1_a_values = self.qfs[0](data["obs"], data["act"])
        qf2_a_values = self.qfs[1](data["obs"], data["act"])
        qf_loss = F.mse_loss(qf1_a_values, next_q_value) + F.mse_loss(qf2_a_values, next_q_value)
        if self.constrained:
            qf_loss = qf_loss + F.mse_loss(self.qfs[2](data["obs"], data["act"]), next_qc_value)
        self.q_optimizer.zero_grad()
        qf_loss.backward()
        self.grads["critic"] = [p.grad.clone() for p in self.q_params]
        self.q_optimizer.step()

        pi, log_pi = self.actor.get_action(data["obs"], eps[1])
        qf1_pi = self.qfs[0](data["obs"], pi)
        qf2_pi = self.qfs[1](data["obs"], pi)
        min_qf_pi = torch.min(qf1_pi, qf2_pi)
        if self.constrained:
            actor_loss = ((self.alpha * log_pi - min_qf_pi + self.lagrange * self.qfs[2](data["obs"], pi))
                          / (1 + self.lagrange)).mean()
        else:
            actor_loss = ((self.alpha * log_pi) - min_qf_pi).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.grads["actor"] = [p.grad.clone() for p in self.actor.parameters()]
        self.actor_optimizer.step()

        alpha_loss = (-self.log_alpha.exp() * (log_pi.detach() + self.target_entropy)).mean()
        if cfg.autotune:
            self.a_optimizer.zero_grad()
            alpha_loss.backward()
            self.grads["log_alpha"] = self.log_alpha.grad.clone()
            self.a_optimizer.step()
            self.alpha = self.log_alpha.exp().item()

        for q, qt in zip(self.qfs, self.qf_targets):
            for param, target_param in zip(q.parameters(), qt.parameters()):
                target_param.data.copy_(cfg.tau * param.data + (1 - cfg.tau) * target_param.data)
        return {"critic_loss": qf_loss.detach(), "actor_loss": actor_loss.detach(), "alpha_loss": alpha_loss.detach()}


def matmul_gflops(n: int, seconds: float = 0.5) -> float:
    """fp32 GFLOP/s of an n×n by n×n matmul on this machine."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(3):
        a @ b
    reps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ b
        reps += 1
    return 2.0 * n ** 3 * reps / (time.perf_counter() - t0) / 1e9


def _random_buffer(obs_dim: int, act_dim: int, n: int = 10_000, seed: int = 0) -> ReplayBuffer:
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(n, obs_dim, act_dim, seed=seed)
    obs = rng.random((n + 1, obs_dim), dtype=np.float32)
    act = rng.uniform(-1, 1, (n, act_dim)).astype(np.float32)
    for i in range(n):
        buf.add(obs[i], act[i], float(rng.normal()), obs[i + 1], bool(rng.random() < 0.02), False,
                cost=float(rng.random() < 0.05))
    return buf


def _rate(step, seconds: float, warmup: int) -> tuple[float, float]:
    """Calls per second of `step`, by wall clock and by this process's CPU time.

    On a machine shared with other jobs the wall rate swings with their load; with one torch
    thread the CPU-time rate measures the work itself and is the steadier comparison.
    """
    for _ in range(warmup):
        step()
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - t0 < seconds:
        step()
        n += 1
    return n / (time.perf_counter() - t0), n / max(time.process_time() - c0, 1e-9)


def bench_one(obs_dim: int, act_dim: int, cfg: SACConfig, seconds: float, rounds: int) -> dict:
    buf = _random_buffer(obs_dim, act_dim)
    agent = Agent(obs_dim, act_dim, cfg, seed=0)
    t0 = time.perf_counter()
    agent.update(buf, gradient_steps=1)
    first_s = time.perf_counter() - t0  # includes torch.compile when enabled
    plain = PlainSAC.from_agent(agent)
    gen = torch.Generator().manual_seed(0)

    def plain_step():
        plain.step(buf.sample(cfg.batch_size), torch.randn(2, cfg.batch_size, act_dim, generator=gen))

    def fast_step():
        agent.update(buf, gradient_steps=10)

    fast, slow, fast_cpu, slow_cpu = [], [], [], []
    for _ in range(rounds):  # interleaved, so that load from others on the machine hits both alike
        wall, cpu = _rate(plain_step, seconds, 3)
        slow.append(wall)
        slow_cpu.append(cpu)
        wall, cpu = _rate(fast_step, seconds, 1)
        fast.append(10 * wall)
        fast_cpu.append(10 * cpu)
    f, s = float(np.median(fast)), float(np.median(slow))
    fc, sc = float(np.median(fast_cpu)), float(np.median(slow_cpu))
    return {"obs_dim": obs_dim, "act_dim": act_dim, "threads": torch.get_num_threads(),
            "fast_steps_per_s": round(f, 1), "plain_steps_per_s": round(s, 1),
            "fast_ms": round(1e3 / f, 3), "plain_ms": round(1e3 / s, 3), "ratio": round(f / s, 3),
            "best_ratio": round(max(fast) / max(slow), 3),
            "fast_cpu_ms": round(1e3 / fc, 3), "plain_cpu_ms": round(1e3 / sc, 3), "cpu_ratio": round(fc / sc, 3),
            "round_ratios": [round(a / b, 3) for a, b in zip(fast, slow)], "first_update_s": round(first_s, 2)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dynshield bench sac", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=1.0, help="measuring time per round and update kind")
    p.add_argument("--rounds", type=int, default=5, help="interleaved rounds; medians (and bests) are reported")
    p.add_argument("--threads", default="1,2", help="comma-separated torch.set_num_threads values to measure")
    p.add_argument("--compile", action="store_true", help="SACConfig.compile=True for the fast path")
    p.add_argument("--batch-size", type=int, default=256)
    args = p.parse_args(argv)
    cfg = SACConfig(batch_size=args.batch_size, compile=args.compile)
    results = []
    for threads in (int(t) for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        for obs_dim, act_dim in ((104, 2), (112, 6)):
            r = bench_one(obs_dim, act_dim, cfg, args.seconds, args.rounds)
            r["matmul_gflops_1024"] = round(matmul_gflops(1024), 1)
            print(f"threads {threads} obs {obs_dim} act {act_dim}: wall fast {r['fast_ms']} / plain {r['plain_ms']} "
                  f"ms/step = {r['ratio']}x; CPU time fast {r['fast_cpu_ms']} / plain {r['plain_cpu_ms']} ms/step = "
                  f"{r['cpu_ratio']}x; matmul {r['matmul_gflops_1024']} GFLOP/s", flush=True)
            results.append(r)
    out = {"bench": "sac", **run_record(), "batch_size": cfg.batch_size, "hidden": list(cfg.hidden),
           "compile": cfg.compile, "results": results}
    print(json_line(out))
    return 0
