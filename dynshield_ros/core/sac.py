"""Soft actor-critic and its two constrained variants, in one update you can read top to bottom.

- `sac`: Haarnoja et al. 2018 ("Soft Actor-Critic Algorithms and Applications"): twin critics with
  Polyak-averaged targets, tanh-squashed Gaussian actor, automatic entropy tuning (target −|A|).
- `sac_lag`: Ray et al. 2019 as in OmniSafe's SACLag: a cost critic Q_c (with target), a multiplier
  λ ≥ 0 learned by gradient on (J_c − cost_limit), actor loss (α·log π − Q + λ·Q_c) / (1 + λ).
- `sac_pid`: Stooke et al. 2020 as in OmniSafe's SACPID: the same actor loss, λ from a PID controller
  on the episode cost (integral with anti-windup, derivative with delay).

The variants differ from SAC only in the lines marked `# [variant]`. J_c is the episode cost given
to `Agent.end_episode`; λ never changes inside `update`.

Speed (DESIGN: the gradient updates bound how much we can train on 2 cores): the critics are one
ensemble evaluated with batched matmuls, the optimisers are fused Adam, the Polyak update is one
foreach call, and `update` syncs with the host once per call, not per gradient step. The maths is
that of the plain update; `test/test_sac.py` checks losses, gradients and parameters against a
straightforward CleanRL-style implementation (`dynshield_ros.cli.bench.sac.PlainSAC`).
"""
from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .spaces import check_layout

VARIANTS = ("sac", "sac_lag", "sac_pid")
DEVICES = ("auto", "cpu", "cuda")
LR_SCHEDULES = ("constant", "linear", "cosine")
POLICY_FORMAT = "dynshield_policy"
POLICY_FORMAT_VERSION = 1


@dataclass
class SACConfig:
    hidden: tuple = (256, 256)
    """Hidden layer sizes of actor and critics (ReLU)."""
    batch_size: int = 256
    """Transitions per gradient step."""
    lr: float = 3e-4
    """Adam learning rate of the actor and of α (and of the critics unless critic_lr is set)."""
    critic_lr: float | None = None
    """Adam learning rate of the critics; None: same as lr."""
    gamma: float = 0.99
    """Discount factor of rewards and costs."""
    tau: float = 0.005
    """Polyak factor of the target critics: θ' ← (1 − τ)·θ' + τ·θ every gradient step."""
    init_alpha: float = 1.0
    """Initial entropy coefficient α."""
    autotune: bool = True
    """Learn α so that the policy entropy tracks target_entropy; False: α stays init_alpha."""
    target_entropy: float | None = None
    """Entropy target of the α loss; None: −|A| (Haarnoja et al. 2018)."""
    log_std_min: float = -5.0
    """Lower bound of the actor's log standard deviation (before tanh squashing)."""
    log_std_max: float = 2.0
    """Upper bound of the actor's log standard deviation."""
    lr_schedule: str = "constant"
    """Learning-rate annealing of all optimisers: constant, linear or cosine."""
    lr_final_fraction: float = 0.1
    """The annealed learning rate ends at this fraction of the initial one."""
    total_updates: int = 0
    """Gradient steps over which the schedule anneals (then stays at the final fraction)."""
    variant: str = "sac"
    """sac, sac_lag (Lagrangian, λ by gradient) or sac_pid (PID-Lagrangian)."""
    cost_limit: float = 0.1
    """d: the episode-cost limit that J_c is held to (same units as the costs summed per episode)."""
    lambda_init: float = 0.0
    """Initial λ (Lagrangian) / initial integral term (PID)."""
    lambda_max: float = 100.0
    """Upper bound of λ (both variants) and of the PID integral (anti-windup)."""
    lambda_lr: float = 0.01
    """Adam learning rate of λ in sac_lag (one step per λ update)."""
    lambda_update_episodes: int = 1
    """λ is updated every this many episodes with the mean of their costs (OmniSafe: one epoch)."""
    lambda_warmup_episodes: int = 0
    """λ stays at lambda_init for this many episodes."""
    pid_kp: float = 0.05
    """Proportional gain on the (EMA-smoothed) cost excess J_c − d."""
    pid_ki: float = 0.01
    """Integral gain: I ← clip(I + ki·(J_c − d), 0, lambda_max) per λ update."""
    pid_kd: float = 0.05
    """Derivative gain on the rise of the smoothed episode cost over pid_d_delay updates."""
    pid_d_delay: int = 10
    """Delay (in λ updates) of the derivative term's comparison value."""
    pid_delta_p_ema_alpha: float = 0.95
    """EMA factor of the proportional term's cost excess (OmniSafe: 0.95)."""
    pid_delta_d_ema_alpha: float = 0.95
    """EMA factor of the derivative term's episode cost (OmniSafe: 0.95)."""
    compile: bool = False
    """torch.compile the loss functions (faster updates after a compile of tens of seconds)."""

    def __post_init__(self):
        checks = [
            (self.variant in VARIANTS, f"variant={self.variant!r}: expected one of {list(VARIANTS)}"),
            (self.lr_schedule in LR_SCHEDULES, f"lr_schedule={self.lr_schedule!r}: expected one of {list(LR_SCHEDULES)}"),
            (self.lr_schedule == "constant" or self.total_updates > 0,
             f"total_updates={self.total_updates}: expected > 0 with lr_schedule={self.lr_schedule!r}"),
            (0.0 <= self.lr_final_fraction <= 1.0, f"lr_final_fraction={self.lr_final_fraction}: expected in [0, 1]"),
            (0.0 <= self.gamma < 1.0, f"gamma={self.gamma}: expected in [0, 1)"),
            (0.0 < self.tau <= 1.0, f"tau={self.tau}: expected in (0, 1]"),
            (self.init_alpha > 0.0, f"init_alpha={self.init_alpha}: expected > 0"),
            (self.batch_size >= 1, f"batch_size={self.batch_size}: expected >= 1"),
            (len(self.hidden) >= 1 and min(self.hidden) >= 1, f"hidden={self.hidden}: expected >= 1 layer of >= 1 unit"),
            (self.lambda_update_episodes >= 1, f"lambda_update_episodes={self.lambda_update_episodes}: expected >= 1"),
            (self.pid_d_delay >= 1, f"pid_d_delay={self.pid_d_delay}: expected >= 1"),
            (0.0 <= self.lambda_init <= self.lambda_max, f"lambda_init={self.lambda_init}: expected in [0, lambda_max={self.lambda_max}]"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"SACConfig: {msg}")
        self.hidden = tuple(int(h) for h in self.hidden)

    @classmethod
    def from_dict(cls, values: dict) -> "SACConfig":
        """Build from a mapping (e.g. a YAML section); unknown keys are an error naming the key."""
        known = {f.name for f in dataclasses.fields(cls)}
        for key in values:
            if key not in known:
                raise ValueError(f"SACConfig: unknown key {key!r}; expected one of {sorted(known)}")
        return cls(**values)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def resolve_device(name: str) -> torch.device:
    """The torch device of a training run: 'cpu', 'cuda' (or 'cuda:N') or 'auto' (cuda when torch
    sees a GPU, else cpu). Asking for cuda where there is none is a ValueError naming the value."""
    kind = str(name).split(":")[0]
    if kind not in DEVICES or (kind != "cuda" and ":" in str(name)):
        raise ValueError(f"train.device={name!r}: expected one of {list(DEVICES)}")
    if kind == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if kind == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"train.device={name!r}: torch {torch.__version__} sees no CUDA GPU on this machine; "
                         "expected cpu or auto")
    return torch.device(name)


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy: obs → hidden (ReLU) → (mean ‖ log std) → a = tanh(mean + std·ε)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple, log_std_min: float, log_std_max: float):
        super().__init__()
        sizes = (obs_dim, *hidden)
        self.trunk = nn.Sequential(*[m for i, o in zip(sizes[:-1], sizes[1:]) for m in (nn.Linear(i, o), nn.ReLU())])
        self.head = nn.Linear(sizes[-1], 2 * act_dim)
        self.act_dim = act_dim
        self.log_std_min, self.log_std_max = log_std_min, log_std_max
        self._cache_layers()
        # Constants as 0-dim float32 tensors: an operation with a Python number first converts it to
        # a tensor, which here costs as much as the operation itself. Buffers, so that .to(device)
        # moves them; not persistent, so that the state dict (and the policy file) is unchanged.
        constants = {"_ls_mid": 0.5 * (log_std_max + log_std_min), "_ls_half": 0.5 * (log_std_max - log_std_min),
                     "_lp_const": act_dim * (0.5 * math.log(2.0 * math.pi) + 2.0 * math.log(2.0)),
                     "_two": 2.0, "_minus_two": -2.0, "_half": 0.5}
        for name, value in constants.items():
            self.register_buffer(name, torch.tensor(float(value)), persistent=False)

    def _cache_layers(self) -> None:
        # (weight, bias) per layer, read directly in forward: cheaper than nn.Module calls, and the
        # same Parameter objects as in the state dict (load_state_dict copies into them).
        self._layers = [(m.weight, m.bias) for m in self.trunk if isinstance(m, nn.Linear)]

    def _apply(self, fn, recurse=True):  # .to(device) may give new Parameter objects: read them again
        out = super()._apply(fn, recurse)
        self._cache_layers()
        return out

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = obs
        for w, b in self._layers:
            x = F.linear(x, w, b).relu_()  # in place: the product's output is not saved for backward
        mean, log_std = F.linear(x, self.head.weight, self.head.bias).chunk(2, dim=-1)
        # Soft bounds on log std (CleanRL / SpinningUp): tanh onto [log_std_min, log_std_max],
        # lo + (hi − lo)·(tanh + 1)/2 written as (hi + lo)/2 + (hi − lo)/2 · tanh.
        return mean, torch.addcmul(self._ls_mid, self._ls_half, torch.tanh(log_std))

    def sample(self, obs: torch.Tensor, eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action a = tanh(u), u = mean + std·ε, and log π(a|s) (B,)."""
        mean, log_std = self(obs)
        u = torch.addcmul(mean, log_std.exp(), eps)
        # log N(u; mean, std) = −ε²/2 − log std − log(2π)/2 with (u − mean)/std = ε, minus
        # log|det da/du| = Σ log(1 − tanh²u) = Σ 2·(log 2 − u − softplus(−2u)), which is exact and
        # finite for large |u|. The constants are summed once: fewer kernels, the same value.
        log_prob = (self._two * (u + F.softplus(self._minus_two * u)) - log_std
                    - self._half * (eps * eps)).sum(-1) - self._lp_const
        return torch.tanh(u), log_prob

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self(obs)[0])


class EnsembleCritic(nn.Module):
    """n independent Q-networks [obs ‖ act] → hidden (ReLU) → 1, evaluated together.

    Member k's first layer is obs·w_obs[k] + act·w_act[k] + bias[0][k] (the rows of one nn.Linear
    on [obs ‖ act], split so that the actor's gradient through Q needs only the action rows); layer
    l > 0 is weight[l-1][k] (in, out) and bias[l][k] (1, out). Initialised as nn.Linear. All members
    see the same input, so the forward is a few batched matmuls instead of n times as many small
    ones. Members 0 and 1 are the twin reward critics; member 2 (variants only) is Q_c.
    """

    def __init__(self, n: int, obs_dim: int, act_dim: int, hidden: tuple):
        super().__init__()
        sizes = (obs_dim + act_dim, *hidden, 1)
        self.n = n
        b0 = 1.0 / math.sqrt(obs_dim + act_dim)
        self.w_obs = nn.Parameter(torch.empty(n, obs_dim, hidden[0]).uniform_(-b0, b0))
        self.w_act = nn.Parameter(torch.empty(n, act_dim, hidden[0]).uniform_(-b0, b0))
        self.weight = nn.ParameterList()
        self.bias = nn.ParameterList([nn.Parameter(torch.empty(n, 1, hidden[0]).uniform_(-b0, b0))])
        for i, o in zip(sizes[1:-1], sizes[2:]):
            bound = 1.0 / math.sqrt(i)
            self.weight.append(nn.Parameter(torch.empty(n, i, o).uniform_(-bound, bound)))
            self.bias.append(nn.Parameter(torch.empty(n, 1, o).uniform_(-bound, bound)))
        self._cache_layers()

    def _cache_layers(self) -> None:
        self._first = (self.w_obs, self.w_act, self.bias[0])  # plain references: no ParameterList lookups
        self._rest = list(zip(self.weight, self.bias[1:]))

    def _apply(self, fn, recurse=True):  # .to(device) may give new Parameter objects: read them again
        out = super()._apply(fn, recurse)
        self._cache_layers()
        return out

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """(B, obs_dim), (B, act_dim) → Q values (n, B)."""
        w_obs, w_act, b0 = self._first
        # in place: the first product's output is not saved for its backward, so autograd allows it,
        # and it saves copying a (n, B, hidden) tensor
        x = torch.baddbmm(b0, obs.expand(self.n, -1, -1), w_obs).baddbmm_(act.expand(self.n, -1, -1), w_act)
        for w, b in self._rest[:-1]:
            x = torch.baddbmm(b, x.relu_(), w)
        # the output layer (one unit) as multiply-and-sum: a (B, hidden)·(hidden, 1) product is a
        # poor fit for a matrix kernel, forward and backward (the same sums, a third of the time)
        w, b = self._rest[-1]
        return x.relu_().mul(w.transpose(1, 2)).sum(-1) + b[..., 0]

    def member_linears(self, k: int, grad: bool = False) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Member k as nn.Linear-shaped (weight (out, in), bias (out,)) pairs, of values or gradients."""
        get = (lambda p: p.grad) if grad else (lambda p: p)
        first = torch.cat([get(self.w_obs)[k], get(self.w_act)[k]]).T
        rest = [get(w)[k].T for w in self.weight]
        return list(zip([first, *rest], [get(b)[k, 0] for b in self.bias]))


def lr_factor(cfg: SACConfig, updates_done: int) -> float:
    """Learning-rate multiplier after `updates_done` gradient steps (1.0 for constant)."""
    if cfg.lr_schedule == "constant":
        return 1.0
    t = min(updates_done / cfg.total_updates, 1.0)
    f = cfg.lr_final_fraction
    if cfg.lr_schedule == "linear":
        return 1.0 - (1.0 - f) * t
    return f + (1.0 - f) * 0.5 * (1.0 + math.cos(math.pi * t))


class FusedAdam:
    """torch.optim.Adam(fused=True)'s update, called directly on a fixed parameter list.

    The same kernel and maths as the library optimiser (step count, bias corrections, ε outside the
    square root, one multi-tensor kernel for all parameters), without the Optimizer machinery,
    whose Python work per step costs more than the kernel itself at these sizes.
    `param_groups[0]["lr"]` is read every step (schedules set it); `state_dict()` and
    `load_state_dict()` use torch.optim.Adam's layout, so either can read the other's state.
    """

    def __init__(self, params: list[torch.Tensor], lr: float, betas: tuple = (0.9, 0.999), eps: float = 1e-8):
        self.params = list(params)
        self.param_groups = [{"lr": float(lr), "betas": tuple(betas), "eps": float(eps), "weight_decay": 0.0,
                              "amsgrad": False, "maximize": False, "foreach": None, "capturable": False,
                              "differentiable": False, "fused": True, "decoupled_weight_decay": False,
                              "params": list(range(len(self.params)))}]
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]
        # One step count for all parameters (they always step together); float32 on the parameters'
        # device, as torch keeps it for the fused kernel.
        device = self.params[0].device if self.params else None
        self.step_count, self._one = torch.zeros((), device=device), torch.ones((), device=device)

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def step(self) -> None:
        g = self.param_groups[0]
        grads = [p.grad for p in self.params]
        if any(gr is None for gr in grads):
            missing = [i for i, gr in enumerate(grads) if gr is None]
            raise ValueError(f"FusedAdam.step: parameters {missing} have no gradient; expected every parameter "
                             "to take part in the loss (they step together)")
        self.step_count.add_(self._one)
        torch._fused_adam_(self.params, grads, self.exp_avg, self.exp_avg_sq, [],
                           [self.step_count] * len(self.params), lr=g["lr"], beta1=g["betas"][0], beta2=g["betas"][1],
                           weight_decay=0.0, eps=g["eps"], amsgrad=False, maximize=False)

    def state_dict(self) -> dict:
        state = {i: {"step": self.step_count.clone(), "exp_avg": m.clone(), "exp_avg_sq": v.clone()}
                 for i, (m, v) in enumerate(zip(self.exp_avg, self.exp_avg_sq))}
        return {"state": state, "param_groups": [dict(self.param_groups[0])]}

    def load_state_dict(self, state: dict) -> None:
        """torch.optim.Adam's state layout; a parameter without an entry (never stepped) starts at zero."""
        n = len(state["param_groups"][0]["params"])
        if n != len(self.params):
            raise ValueError(f"FusedAdam.load_state_dict: the state is for {n} parameters; "
                             f"this optimiser has {len(self.params)}")
        steps = {float(st["step"]) for st in state["state"].values()}
        if len(steps) > 1:
            raise ValueError(f"FusedAdam.load_state_dict: parameters at different step counts {sorted(steps)}; "
                             "expected one count (they always step together)")
        with torch.no_grad():
            for i, p in enumerate(self.params):
                st = state["state"].get(i)
                if st is None:
                    self.exp_avg[i].zero_()
                    self.exp_avg_sq[i].zero_()
                    continue
                if st["exp_avg"].shape != p.shape:
                    raise ValueError(f"FusedAdam.load_state_dict: parameter {i} has shape "
                                     f"{tuple(st['exp_avg'].shape)} in the state; expected {tuple(p.shape)}")
                self.exp_avg[i].copy_(st["exp_avg"])
                self.exp_avg_sq[i].copy_(st["exp_avg_sq"])
            self.step_count.fill_(steps.pop() if steps else 0.0)
        group = state["param_groups"][0]
        self.param_groups[0].update(lr=float(group["lr"]), betas=tuple(group["betas"]), eps=float(group["eps"]))


def _as_batch(obs) -> tuple[torch.Tensor, bool]:
    x = torch.as_tensor(np.asarray(obs, dtype=np.float32))
    return (x.unsqueeze(0), True) if x.dim() == 1 else (x, False)


class Agent:
    """A SAC-family agent: actor, ensemble critics with targets, α, and for the variants Q_c and λ.

    Networks, optimiser states and the update's tensors live on `device`; the random draws (the
    initial weights, the update's noise, sampled actions) are made on the CPU and copied there, so
    a seed draws the same numbers on every device. `act` takes and returns numpy arrays."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: SACConfig | None = None, seed: int = 0,
                 device: str | torch.device = "cpu"):
        self.cfg = cfg = cfg or SACConfig()
        self.obs_dim, self.act_dim, self.seed = int(obs_dim), int(act_dim), int(seed)
        self.device = dev = torch.device(device)
        self.constrained = cfg.variant != "sac"
        n_critics = 3 if self.constrained else 2  # [variant] the cost critic Q_c is member 2
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.actor = Actor(obs_dim, act_dim, cfg.hidden, cfg.log_std_min, cfg.log_std_max).to(dev)
            self.critic = EnsembleCritic(n_critics, obs_dim, act_dim, cfg.hidden).to(dev)
        self.critic_target = EnsembleCritic(n_critics, obs_dim, act_dim, cfg.hidden).to(dev)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.target_entropy = float(-act_dim if cfg.target_entropy is None else cfg.target_entropy)
        # constants of the update as 0-dim tensors (see Actor)
        c = lambda v: torch.tensor(float(v), device=dev)  # noqa: E731
        self._target_entropy, self._gamma = c(self.target_entropy), c(cfg.gamma)
        self._one, self._batch = c(1.0), c(cfg.batch_size)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), requires_grad=cfg.autotune, device=dev)
        self.actor_params = list(self.actor.parameters())
        self.critic_params = list(self.critic.parameters())
        self.target_params = list(self.critic_target.parameters())
        critic_lr = cfg.lr if cfg.critic_lr is None else cfg.critic_lr
        # Actor and α step together: their losses share no parameters, so one backward and one
        # fused Adam call give the same result as two.
        self.policy_params = self.actor_params + ([self.log_alpha] if cfg.autotune else [])
        self.critic_opt = FusedAdam(self.critic_params, lr=critic_lr)
        self.actor_opt = FusedAdam(self.policy_params, lr=cfg.lr)
        self._base_lrs = [(self.critic_opt, critic_lr), (self.actor_opt, cfg.lr)]
        # λ: a tensor so the actor loss reads it without a host sync.
        self.lagrange = torch.tensor(float(cfg.lambda_init), requires_grad=cfg.variant == "sac_lag", device=dev)
        self.lambda_opt = torch.optim.Adam([self.lagrange], lr=cfg.lambda_lr) if cfg.variant == "sac_lag" else None
        self.pid = {"integral": float(cfg.lambda_init), "delta_p": 0.0, "cost_d": 0.0,
                    "cost_ds": [0.0]}  # cost_ds: the last pid_d_delay smoothed costs, oldest first
        self.updates = 0
        self.episodes = 0
        self._pending_costs: list[float] = []
        self.gen = torch.Generator().manual_seed(seed)
        self._critic_loss = torch.compile(self._critic_loss_eager) if cfg.compile else self._critic_loss_eager
        self._actor_loss = torch.compile(self._actor_loss_eager) if cfg.compile else self._actor_loss_eager

    # ---------------------------------------------------------------- acting
    def act(self, obs, deterministic: bool = False) -> np.ndarray:
        """obs (obs_dim,) or (B, obs_dim) → action in [-1, 1], (act_dim,) or (B, act_dim)."""
        x, single = _as_batch(obs)
        x = x.to(self.device)
        with torch.inference_mode():
            if deterministic:
                a = self.actor.deterministic(x)
            else:
                eps = torch.randn(x.shape[0], self.act_dim, generator=self.gen).to(self.device)
                a = self.actor.sample(x, eps)[0]
        a = a.cpu().numpy()
        return a[0] if single else a

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    @property
    def lambda_(self) -> float:
        return float(self.lagrange.detach())

    # ---------------------------------------------------------------- learning
    def _critic_loss_eager(self, b: dict, eps: torch.Tensor, alpha: torch.Tensor):
        """Σ_k E[(Q_k(s,a) − y_k)²] with the soft TD target y (Haarnoja et al. 2018, eqs. 5, 3)."""
        with torch.no_grad():
            next_a, next_log_prob = self.actor.sample(b["next_obs"], eps)
            q_next = self.critic_target(b["next_obs"], next_a)
            v_next = torch.min(q_next[0], q_next[1]) - alpha * next_log_prob
            bootstrap = self._gamma * (self._one - b["terminated"])  # terminations stop bootstrapping
            y = (b["reward"] + bootstrap * v_next).expand(2, -1)
            if self.constrained:  # [variant] cost target: no entropy term; same sampled a' (OmniSafe: mean action)
                y_c = b["cost"] + bootstrap * q_next[2]
                y = torch.cat([y, y_c.unsqueeze(0)])
        q = self.critic(b["obs"], b["act"])
        if q.shape[1] != self.cfg.batch_size:
            raise ValueError(f"critic loss: batch of {q.shape[1]}; this agent's batch_size is {self.cfg.batch_size}")
        # Σ_k mean_B (Q_k − y_k)²: one fused kernel (and one in the backward) instead of four.
        return F.mse_loss(q, y, reduction="sum") / self._batch, q

    def _actor_loss_eager(self, obs: torch.Tensor, eps: torch.Tensor, alpha: torch.Tensor,
                          lagrange: torch.Tensor):
        """E[α·log π(a|s) − min_k Q_k(s,a)], a ~ π (Haarnoja et al. 2018, eq. 7)."""
        a, log_prob = self.actor.sample(obs, eps)
        q = self.critic(obs, a)
        loss = alpha * log_prob - torch.min(q[0], q[1])
        if self.constrained:  # [variant] OmniSafe SACLag/SACPID: (α·log π − Q + λ·Q_c) / (1 + λ)
            loss = (loss + lagrange * q[2]) / (self._one + lagrange)
        return loss.mean(), log_prob, q

    def _gradient_step(self, b: dict, eps: torch.Tensor) -> torch.Tensor:
        """One update of critics, actor, α and targets on batch b with noise eps (2, B, act_dim).

        Returns the metrics as one tensor (see METRICS) so that no value leaves the graph here.
        """
        alpha = self.log_alpha.detach().exp()

        critic_loss, q_data = self._critic_loss(b, eps[0], alpha)
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()

        # The actor loss sees the updated critics; gradients only for the actor (not the critics).
        actor_loss, log_prob, q_pi = self._actor_loss(b["obs"], eps[1], alpha, self.lagrange.detach())
        # α loss J(α) = E[−α·(log π + H̄)] (Haarnoja et al. 2018, eq. 18), on the same sample.
        alpha_loss = -(self.log_alpha.exp() * (log_prob.detach() + self._target_entropy)).mean()
        self.actor_opt.zero_grad()
        (actor_loss + alpha_loss if self.cfg.autotune else actor_loss).backward(inputs=self.policy_params)
        self.actor_opt.step()

        with torch.no_grad():
            torch._foreach_lerp_(self.target_params, self.critic_params, self.cfg.tau)
            cost_q = q_pi[2].mean() if self.constrained else alpha.new_zeros(())
            return torch.stack([critic_loss.detach(), actor_loss.detach(), alpha, alpha_loss.detach(),
                                -log_prob.mean().detach(), q_data[:2].mean().detach(), cost_q])

    METRICS = ("critic_loss", "actor_loss", "alpha", "alpha_loss", "entropy", "q", "cost_q")

    def set_lr(self) -> float:
        """Apply the schedule for the current update count; returns the multiplier."""
        if self.cfg.lr_schedule == "constant":
            return 1.0
        f = lr_factor(self.cfg, self.updates)
        for opt, base in self._base_lrs:
            for group in opt.param_groups:
                group["lr"] = base * f
        return f

    def update(self, buffer, gradient_steps: int = 1) -> dict[str, float]:
        """`gradient_steps` updates on uniform batches of `buffer`; metrics averaged over them."""
        total = None
        for _ in range(int(gradient_steps)):
            self.set_lr()
            batch = buffer.sample(self.cfg.batch_size)
            eps = torch.randn(2, self.cfg.batch_size, self.act_dim, generator=self.gen).to(self.device)
            m = self._gradient_step(batch, eps)
            total = m if total is None else total + m
            self.updates += 1
        if total is None:
            return {}
        out = dict(zip(self.METRICS, (total / gradient_steps).tolist()))
        if not self.constrained:
            del out["cost_q"]
        else:
            out["lambda"] = self.lambda_
        out["lr"] = self.cfg.lr * lr_factor(self.cfg, self.updates - 1)
        return out

    # ---------------------------------------------------------------- λ (variants only)
    def end_episode(self, episode_cost: float) -> None:
        """Record one episode's cost J_c; every lambda_update_episodes episodes update λ (no-op for sac)."""
        self.episodes += 1
        if not self.constrained or self.episodes <= self.cfg.lambda_warmup_episodes:
            return
        self._pending_costs.append(float(episode_cost))
        if len(self._pending_costs) < self.cfg.lambda_update_episodes:
            return
        j_c = sum(self._pending_costs) / len(self._pending_costs)
        self._pending_costs.clear()
        cfg = self.cfg
        if cfg.variant == "sac_lag":  # [variant] Ray et al. 2019: λ ← λ + lr·(J_c − d), kept in [0, λ_max]
            self.lambda_opt.zero_grad()
            (-self.lagrange * (j_c - cfg.cost_limit)).backward()
            self.lambda_opt.step()
            with torch.no_grad():
                self.lagrange.clamp_(0.0, cfg.lambda_max)
        else:  # [variant] Stooke et al. 2020, OmniSafe PIDLagrangian.pid_update
            p = self.pid
            delta = j_c - cfg.cost_limit
            p["integral"] = min(max(0.0, p["integral"] + cfg.pid_ki * delta), cfg.lambda_max)  # anti-windup
            p["delta_p"] = cfg.pid_delta_p_ema_alpha * p["delta_p"] + (1 - cfg.pid_delta_p_ema_alpha) * delta
            p["cost_d"] = cfg.pid_delta_d_ema_alpha * p["cost_d"] + (1 - cfg.pid_delta_d_ema_alpha) * j_c
            derivative = max(0.0, p["cost_d"] - p["cost_ds"][0])  # rise over the last pid_d_delay updates
            lam = cfg.pid_kp * p["delta_p"] + p["integral"] + cfg.pid_kd * derivative
            p["cost_ds"] = (p["cost_ds"] + [p["cost_d"]])[-cfg.pid_d_delay:]
            with torch.no_grad():
                self.lagrange.fill_(min(max(0.0, lam), cfg.lambda_max))

    # ---------------------------------------------------------------- checkpoints and policy files
    def state_dict(self) -> dict:
        """Everything needed to continue training bit-for-bit (loadable with weights_only=True)."""
        return {
            "config": self.cfg.to_dict(), "obs_dim": self.obs_dim, "act_dim": self.act_dim, "seed": self.seed,
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(), "log_alpha": self.log_alpha.detach().clone(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "lagrange": self.lagrange.detach().clone(),
            "lambda_opt": self.lambda_opt.state_dict() if self.lambda_opt else None,
            "pid": {k: (list(v) if isinstance(v, list) else v) for k, v in self.pid.items()},
            "updates": self.updates, "episodes": self.episodes, "pending_costs": list(self._pending_costs),
            "rng": self.gen.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        for key in ("obs_dim", "act_dim"):
            if state[key] != getattr(self, key):
                raise ValueError(f"Agent.load_state_dict: {key} is {state[key]}; this agent has {getattr(self, key)}")
        if state["config"]["variant"] != self.cfg.variant:
            raise ValueError(f"Agent.load_state_dict: variant is {state['config']['variant']!r}; "
                             f"this agent is {self.cfg.variant!r}")
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
            self.lagrange.copy_(state["lagrange"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        if self.lambda_opt is not None:
            self.lambda_opt.load_state_dict(state["lambda_opt"])
        self.pid = {k: (list(v) if isinstance(v, list) else v) for k, v in state["pid"].items()}
        self.updates, self.episodes = int(state["updates"]), int(state["episodes"])
        self._pending_costs = list(state["pending_costs"])
        self.gen.set_state(state["rng"])

    def save_policy(self, path: str, metadata: dict) -> None:
        """Write the policy file of DESIGN §7: actor weights + metadata, atomically.

        `metadata` should hold `layout` (spaces.layout(...)), method, env, seed, steps and the
        training config; values must be plain Python / tensors (checked by reloading before the
        file replaces any previous one).
        """
        save_policy_file(path, self.actor, self.obs_dim, self.act_dim, self.cfg, metadata)


def save_policy_file(path: str, actor: Actor, obs_dim: int, act_dim: int, cfg: SACConfig, metadata: dict) -> None:
    payload = {
        "format": POLICY_FORMAT, "format_version": POLICY_FORMAT_VERSION,
        "obs_dim": obs_dim, "act_dim": act_dim, "sac": cfg.to_dict(),
        "actor": {k: v.detach().cpu().clone() for k, v in actor.state_dict().items()},  # loads anywhere
        "metadata": dict(metadata),
    }
    # a value weights_only cannot read fails here, not at load
    atomic_write(path, lambda f: torch.save(payload, f), verify=lambda tmp: torch.load(tmp, weights_only=True))


def atomic_write(path: str, write: Callable[[Any], None], verify: Callable[[str], Any] | None = None) -> None:
    """`write(binary_file)` into a temporary file beside `path`, fsync, optionally
    `verify(tmp_path)`, then rename over `path`: a kill at any moment leaves the old file or the
    new one, never a torn one. The file is opened like any other, so it gets the usual permissions."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".{os.path.basename(path)}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        if verify is not None:
            verify(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


class Policy:
    """A loaded policy file: the actor only, for inference (no autograd)."""

    def __init__(self, actor: Actor, obs_dim: int, act_dim: int, metadata: dict, sac: dict, seed: int = 0):
        self.actor = actor.eval().requires_grad_(False)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.metadata, self.sac = metadata, sac
        self.verified = False
        """Whether the manifest beside the file vouched for it (set by load_policy)."""
        self.gen = torch.Generator().manual_seed(seed)
        # The deterministic action tanh(mean(obs)) in float32 numpy: for one observation per tick the
        # few matrix-vector products cost less than torch's per-call work (tensor wrapping,
        # inference mode, dispatch), which was most of the node's inference time.
        layers = [(w.detach().numpy().T.copy(), b.detach().numpy().copy()) for w, b in actor._layers]
        head_w, head_b = actor.head.weight.detach().numpy(), actor.head.bias.detach().numpy()
        self._mean_layers = [*layers, (head_w[:act_dim].T.copy(), head_b[:act_dim].copy())]

    @property
    def layout(self) -> dict | None:
        return self.metadata.get("layout")

    def act(self, obs, deterministic: bool = True) -> np.ndarray:
        """obs (obs_dim,) or (B, obs_dim) → action in [-1, 1] with the same batch shape."""
        x = np.asarray(obs, dtype=np.float32)
        if x.ndim not in (1, 2) or x.shape[-1] != self.obs_dim:
            raise ValueError(f"Policy.act: obs has {x.shape[-1] if x.ndim else 0} values in shape {x.shape}; "
                             f"this policy expects ({self.obs_dim},) or (B, {self.obs_dim})")
        if deterministic:
            for w, b in self._mean_layers[:-1]:
                x = np.maximum(x @ w + b, 0.0)
            w, b = self._mean_layers[-1]
            return np.tanh(x @ w + b)
        x, single = _as_batch(x)
        with torch.inference_mode():
            a = self.actor.sample(x, torch.randn(x.shape[0], self.act_dim, generator=self.gen))[0].numpy()
        return a[0] if single else a


def check_policy_layout(metadata: dict, expected_layout: dict, path: str) -> None:
    """ValueError naming the field where a policy's stored observation/action layout differs."""
    stored = metadata.get("layout")
    if not isinstance(stored, dict):
        raise ValueError(f"{path}: metadata field 'layout' missing; expected {expected_layout!r}")
    check_layout(stored, expected_layout, source=path)


def read_policy_file(path: str) -> tuple[dict, bool]:
    """(the file's contents, whether its folder's manifest vouched for it), read with torch.load
    weights_only=True after the manifest check. A damaged, truncated or code-carrying file, or one
    its manifest does not match, is a `manifest.PolicyFileError` (a ValueError): one line naming it."""
    from .manifest import PolicyFileError, verify  # noqa: PLC0415

    verified = verify(path)
    try:
        data = torch.load(path, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise PolicyFileError(f"{path}: no such file") from None
    except Exception as exc:  # noqa: BLE001 — whatever torch makes of a bad file, it is one clear line
        text = str(exc).strip()
        first = text.splitlines()[0] if text else type(exc).__name__
        what = ("it holds code or objects a policy file never has (refused by torch.load weights_only)"
                if "weights_only" in text or "Weights only" in text else f"unreadable ({first[:160]})")
        raise PolicyFileError(f"{path}: not a usable policy file: {what}") from None
    if not isinstance(data, dict) or not isinstance(data.get("metadata"), dict):
        raise PolicyFileError(f"{path}: not a {POLICY_FORMAT} file (no metadata)")
    return data, verified


def load_policy(path: str, expected_layout: dict | Callable[[dict], dict] | None = None) -> Policy:
    """Load a policy file (`read_policy_file`: manifest check, torch.load weights_only=True); a
    layout mismatch is a ValueError naming the field. `expected_layout` may be a function of the
    file's metadata (the ablation's supervisor says with_goal itself). `Policy.verified` says
    whether a manifest vouched for the file."""
    data, verified = read_policy_file(path)
    if not isinstance(data, dict) or data.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path}: not a {POLICY_FORMAT} file (field 'format' is "
                         f"{data.get('format') if isinstance(data, dict) else type(data).__name__!r})")
    if data.get("format_version") != POLICY_FORMAT_VERSION:
        raise ValueError(f"{path}: field 'format_version' is {data.get('format_version')!r}; "
                         f"this code reads {POLICY_FORMAT_VERSION}")
    metadata = data["metadata"]
    if callable(expected_layout):
        expected_layout = expected_layout(metadata)
    if expected_layout is not None:
        check_policy_layout(metadata, expected_layout, path)
    sac = data["sac"]
    actor = Actor(data["obs_dim"], data["act_dim"], tuple(sac["hidden"]), sac["log_std_min"], sac["log_std_max"])
    actor.load_state_dict(data["actor"])
    policy = Policy(actor, data["obs_dim"], data["act_dim"], metadata, sac)
    policy.verified = verified
    return policy
