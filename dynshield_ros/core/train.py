"""The one training loop for all six methods (DESIGN §1, §6).

Per env step: task_step → supervisor_step → shield_step (core.pipeline) → world.step → rewards →
replay buffers → gradient steps (supervisor 2 : task 1 by default). A run folder holds
`config.json` (full resolved config, seed, code version), `metrics.csv`, `checkpoint.pt`
(networks, optimisers, buffers, RNG states, counters, world and loop state — written atomically)
and the policy files `task.pt` / `supervisor.pt`. `Trainer.resume` continues a killed run from its
last checkpoint exactly where it was.
"""
from __future__ import annotations

import csv
import dataclasses
import json
import os
import platform
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np
import torch

from . import config as core_config
from . import spaces
from .config import Config, code_version
from .manifest import write_manifest
from .pipeline import (METHOD_SPEC, check_method, control_tick, make_shield, observe, supervisor_reward,
                       task_reward, task_step)
from .replay import ReplayBuffer
from .sac import Agent, SACConfig, atomic_write, resolve_device
from .world import World


@dataclass
class TrainConfig:
    method: str = "ours"
    """One of core.pipeline.METHODS."""
    seed: int = 0
    """Seeds the world, the agents, the buffers and the warm-up actions."""
    total_steps: int = 200_000
    """Env steps of the run (also the horizon of the supervisor's learning-rate annealing)."""
    start_steps: int = 2000
    """Uniform random actions of both agents before the policies act."""
    update_after: int = 1000
    """First gradient step after this many env steps."""
    task_updates_per_step: int = 1
    """Task-agent gradient steps per env step."""
    supervisor_updates_per_step: int = 2
    """Supervisor gradient steps per env step (more than the task agent, paper §4)."""
    buffer_size: int = 300_000
    """Capacity of each agent's replay buffer."""
    collision_copies: int = 3
    """The supervisor stores every collision/stuck transition this many times (paper §4)."""
    r_goal: float = 10.0
    """Task reward for a reached goal."""
    r_collision: float = 100.0
    """Supervisor penalty on collision."""
    r_stuck: float | None = None
    """Supervisor penalty when stuck; None: r_collision (the paper: one penalty for both)."""
    supervisor_goal_reward: float = 10.0
    """ours_goal only: supervisor reward for a reached goal (the ablation)."""
    cost_collision: float = 1.0
    """Cost of a collision for the constrained baselines."""
    metrics_every: int = 1000
    """Env steps between metric rows."""
    checkpoint_every: int = 10_000
    """Env steps between checkpoints (0: only at the start, the end and by checkpoint_every_s)."""
    checkpoint_every_s: float = 600.0
    """Wall-clock seconds after which the next env step also checkpoints (0: no time bound): a kill
    loses at most this much training, however slow the steps are."""
    torch_threads: int = 1
    """torch intra-op threads of this run (0: leave torch's default)."""
    device: str = "cpu"
    """Where the networks and replay buffers live: cpu, cuda (cuda:N) or auto (cuda if there is a
    GPU, else cpu). The random draws are the same on every device; the arithmetic is not, so only
    cpu reproduces cpu runs bit for bit."""
    sac_common: dict = field(default_factory=dict)
    """SACConfig values for every agent."""
    sac_task: dict = field(default_factory=dict)
    """SACConfig values for the task agent."""
    sac_supervisor: dict = field(default_factory=dict)
    """SACConfig values for the supervisor."""
    sac_variant: dict = field(default_factory=dict)
    """SACConfig values per constrained variant: {'sac_lag': {...}, 'sac_pid': {...}}."""

    def __post_init__(self):
        check_method(self.method)
        resolve_device(self.device)  # a bad name, or cuda without a GPU, fails here: before any training
        for name in ("total_steps", "buffer_size", "metrics_every", "collision_copies"):
            if getattr(self, name) < 1:
                raise ValueError(f"train.{name}={getattr(self, name)}: expected >= 1")
        for name in ("start_steps", "update_after", "task_updates_per_step", "supervisor_updates_per_step",
                     "checkpoint_every", "checkpoint_every_s", "torch_threads"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.{name}={getattr(self, name)}: expected >= 0")


def train_config_from(cfg: Config, **overrides: Any) -> TrainConfig:
    """TrainConfig from the `train:` and `sac:` sections of the loaded config, then `overrides`."""
    values = dict(cfg.extra.get("train", {}) or {})
    sac = dict(cfg.extra.get("sac", {}) or {})
    values.update(sac_common=dict(sac.get("common", {}) or {}), sac_task=dict(sac.get("task", {}) or {}),
                  sac_supervisor=dict(sac.get("supervisor", {}) or {}),
                  sac_variant={k: dict(sac.get(k, {}) or {}) for k in ("sac_lag", "sac_pid")})
    values.update({k: v for k, v in overrides.items() if v is not None})
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    for key in values:
        if key not in known:
            raise ValueError(f"config train.{key}: unknown key; expected one of {sorted(known)}")
    return TrainConfig(**values)


class EpisodeSink(Protocol):
    """Receives every tick (for MCAP recording). Core passes arrays; the sink makes messages."""

    def begin_episode(self, episode: int, step: int) -> None: ...

    def tick(self, record: dict) -> None: ...

    def end_episode(self, episode: int, step: int, events: list[str]) -> None: ...


def atomic_write_text(path: str, text: str) -> None:
    """Write `text` to `path` via a temporary file and a rename: a kill leaves the old or the new file."""
    atomic_write(path, lambda f: f.write(text.encode("utf-8")))


def atomic_torch_save(obj: Any, path: str) -> None:
    atomic_write(path, lambda f: torch.save(obj, f))


METRIC_FIELDS = ["step", "episodes", "goals", "collisions", "stuck", "goals_to_collisions",
                 "task_return", "supervisor_return", "episode_cost", "task_alpha", "supervisor_alpha",
                 "task_log_pi", "supervisor_log_pi",
                 "lambda", "task_critic_loss", "supervisor_critic_loss", "shield_fallbacks",
                 "shield_solve_ms_median", "shield_solve_ms_p99", "steps_per_s", "wall_s"]


class Trainer:
    """Runs one method on one environment. `run()` trains to total_steps, checkpointing."""

    def __init__(self, cfg: Config, tcfg: TrainConfig, out_dir: str | None = None,
                 sink: EpisodeSink | None = None):
        self.cfg, self.tcfg, self.out_dir, self.sink = cfg, tcfg, out_dir, sink
        if cfg.shield.weight_smoothing != 0.0:
            raise ValueError(f"shield.weight_smoothing={cfg.shield.weight_smoothing}: expected 0 in training (the "
                             "supervisor learns with its weights as they are); the filter is for evaluation and the nodes")
        if tcfg.torch_threads:
            torch.set_num_threads(tcfg.torch_threads)
        self.shield_mode, self.has_supervisor, self.sup_goal, variant = METHOD_SPEC[tcfg.method]
        seed = tcfg.seed
        self.device = resolve_device(tcfg.device)
        self.world = World(cfg)
        self.shield = make_shield(self.shield_mode, cfg)
        self.rng = np.random.default_rng([seed, 7])  # warm-up actions
        task_cfg = SACConfig.from_dict({**tcfg.sac_common, **tcfg.sac_task, **tcfg.sac_variant.get(variant, {}),
                                        "variant": variant})
        self.task = Agent(spaces.task_obs_dim(cfg), 2, task_cfg, seed=seed, device=self.device)
        self.task_buf = ReplayBuffer(tcfg.buffer_size, spaces.task_obs_dim(cfg), 2, seed=seed, device=self.device)
        self.sup = self.sup_buf = None
        if self.has_supervisor:
            sup_values = {**tcfg.sac_common, **tcfg.sac_supervisor, "variant": "sac"}
            if sup_values.get("lr_schedule", "constant") != "constant" and not sup_values.get("total_updates"):
                sup_values["total_updates"] = max(1, (tcfg.total_steps - tcfg.update_after) * tcfg.supervisor_updates_per_step)
            sup_dim = spaces.supervisor_obs_dim(cfg, self.sup_goal)
            self.sup = Agent(sup_dim, 2 + cfg.lidar.n_sectors, SACConfig.from_dict(sup_values), seed=seed + 10_000,
                             device=self.device)
            self.sup_buf = ReplayBuffer(tcfg.buffer_size, sup_dim, 2 + cfg.lidar.n_sectors, seed=seed + 10_000,
                                        device=self.device)
        # counters (checkpointed)
        self.sessions: list[dict] = []  # {"code_version", "from_step"} of each start() of this run
        # the code this process imported: asked once, not at each save (the tree may change meanwhile)
        self.code_version = code_version()
        self.step = 0
        self.episodes = 0
        self.totals = {"goal_reached": 0, "collision": 0, "stuck": 0, "time_limit": 0, "fallbacks": 0}
        self.recent = {"task_return": deque(maxlen=10), "supervisor_return": deque(maxlen=10),
                       "episode_cost": deque(maxlen=10)}
        self.last_update: dict[str, dict] = {"task": {}, "supervisor": {}}
        self._solve_times: list[float] = []
        self._state: dict | None = None  # the loop's in-episode state
        self._wall0 = time.monotonic()
        self._wall_prev = (self._wall0, 0)
        self._wall_before = 0.0  # wall time of earlier sessions of a resumed run
        self._wall_checkpoint = self._wall0  # monotonic time of the last checkpoint
        self.stop_requested: str | None = None  # why advance() should stop after the current step

    # ----- episode state ------------------------------------------------------------------------
    def _observe(self, res) -> tuple[np.ndarray, np.ndarray]:
        return observe(res.ranges, self.cfg)

    def _new_episode(self) -> None:
        res = self.world.reset(self.tcfg.seed if self.episodes == 0 else None)
        if self.shield is not None:
            self.shield.reset()  # no warm start across episodes
        scan01, sectors = self._observe(res)
        self._state = {"res": res, "scan01": scan01, "sectors": sectors, "a_prev": np.zeros(2),
                       "task_return": 0.0, "sup_return": 0.0, "cost": 0.0, "pending_sup": None,
                       "episode_events": []}
        if self.sink is not None:
            self.sink.begin_episode(self.world.episode, self.step)

    # ----- one env step -------------------------------------------------------------------------
    def train_step(self) -> dict:
        """One env step with its gradient steps; returns the tick record."""
        if self._state is None:
            self._new_episode()
        st, t = self._state, self.tcfg
        warm = self.step < t.start_steps
        tick = control_tick(
            self.cfg, self.shield, self.task, self.sup, st["scan01"], st["sectors"], st["a_prev"],
            st["res"].pose, st["res"].goal, self.sup_goal, deterministic=False,
            task_action=self.rng.uniform(-1.0, 1.0, size=2) if warm else None,
            sup_action=self.rng.uniform(-1.0, 1.0, size=2 + self.cfg.lidar.n_sectors) if warm and self.sup else None)
        task_obs, a_rl, a_rl_vel = tick.task_obs, tick.a_rl, tick.a_rl_vel
        sup_obs, sup_a, weights, out = tick.sup_obs, tick.sup_action, tick.weights, tick.shield
        if self.has_supervisor and st["pending_sup"] is not None:
            p = st["pending_sup"]  # finish the previous supervisor transition with this obs
            self.sup_buf.add(p["obs"], p["act"], p["reward"], sup_obs, False, False)
            st["pending_sup"] = None
        if out.status == "fallback":
            self.totals["fallbacks"] += 1
        if self.shield is not None:
            self._solve_times.append(out.solve_time_s)
        applied = np.asarray(out.action, dtype=np.float64)
        prev = st["res"]
        # what the node graph sees at this tick (observation time) and what it commanded
        record = {"step": self.step + 1, "t_ns": int(round(self.world.sim_time_s * 1e9)),
                  "ranges": prev.ranges, "pose": prev.pose, "velocity": prev.velocity, "goal": prev.goal,
                  "a_rl_vel": a_rl_vel, "weights": weights, "applied": applied,
                  "shield_status": out.status, "shield_reason": out.reason}
        res = self.world.step(float(applied[0]), float(applied[1]))
        record["events"] = list(res.events)
        record["events_t_ns"] = int(round(self.world.sim_time_s * 1e9))
        self.step += 1
        ev = res.events
        for e in ev:
            if e in self.totals:
                self.totals[e] += 1
        collided, stuck = "collision" in ev, "stuck" in ev
        scan01, sectors = self._observe(res)
        # task transition (no collision penalty; collisions cost the constrained variants)
        r_task = task_reward("goal_reached" in ev, res.goal_distance_before, res.goal_distance_after, t.r_goal)
        cost = t.cost_collision if collided else 0.0
        next_task_obs = spaces.task_obs(scan01, applied, res.pose, res.goal, self.cfg)
        self.task_buf.add(task_obs, a_rl, r_task, next_task_obs, res.terminated, res.truncated, cost=cost)
        st["task_return"] += r_task
        st["cost"] += cost
        if self.has_supervisor:
            min_dist = float(st["scan01"].min() * self.cfg.lidar.range_max_m)
            a_mpc = spaces.velocity_to_action(applied, self.cfg)
            penalty = t.r_collision if collided or t.r_stuck is None else t.r_stuck
            r_sup = supervisor_reward(collided or stuck, min_dist, a_rl, a_mpc, penalty)
            if self.sup_goal and "goal_reached" in ev:
                r_sup += t.supervisor_goal_reward
            st["sup_return"] += r_sup
            if res.terminated:
                self.sup_buf.add(sup_obs, sup_a, r_sup, sup_obs, True, False,
                                 copies=t.collision_copies)
            elif res.truncated:
                # bootstrap through the time limit: next obs with the task agent's next proposal
                _, _, a_next = task_step(self.task, scan01, applied, res.pose, res.goal, self.cfg, deterministic=True)
                goal_feat = spaces.goal_features(res.pose, res.goal, self.cfg) if self.sup_goal else None
                nxt = spaces.supervisor_obs(scan01, a_next, applied, sectors, self.cfg, goal_feat)
                self.sup_buf.add(sup_obs, sup_a, r_sup, nxt, False, True)
            else:
                st["pending_sup"] = {"obs": sup_obs, "act": sup_a, "reward": r_sup}
        st.update(res=res, scan01=scan01, sectors=sectors, a_prev=applied)
        if self.sink is not None:
            self.sink.tick(record)
        # gradient steps
        if self.step >= t.update_after:
            if t.task_updates_per_step and len(self.task_buf):
                self.last_update["task"] = self.task.update(self.task_buf, t.task_updates_per_step)
            if self.has_supervisor and t.supervisor_updates_per_step and len(self.sup_buf):
                self.last_update["supervisor"] = self.sup.update(self.sup_buf, t.supervisor_updates_per_step)
        if res.terminated or res.truncated:
            self._end_episode(ev)
        return record

    def _end_episode(self, events: list[str]) -> None:
        st = self._state
        self.episodes += 1
        self.task.end_episode(st["cost"])
        self.recent["task_return"].append(st["task_return"])
        self.recent["supervisor_return"].append(st["sup_return"])
        self.recent["episode_cost"].append(st["cost"])
        if self.sink is not None:
            self.sink.end_episode(self.world.episode, self.step, list(events))
        self._state = None

    # ----- metrics ------------------------------------------------------------------------------
    def metrics(self) -> dict:
        now = time.monotonic()
        t_prev, s_prev = self._wall_prev
        rate = (self.step - s_prev) / max(now - t_prev, 1e-9)
        self._wall_prev = (now, self.step)
        goals, cols = self.totals["goal_reached"], self.totals["collision"]
        mean = lambda d: float(np.mean(d)) if len(d) else float("nan")  # noqa: E731
        st = np.array(self._solve_times) * 1e3
        self._solve_times.clear()
        tu, su = self.last_update["task"], self.last_update["supervisor"]
        return {"step": self.step, "episodes": self.episodes, "goals": goals, "collisions": cols,
                "stuck": self.totals["stuck"], "goals_to_collisions": goals / max(cols, 1),
                "task_return": mean(self.recent["task_return"]),
                "supervisor_return": mean(self.recent["supervisor_return"]),
                "episode_cost": mean(self.recent["episode_cost"]),
                "task_alpha": self.task.alpha, "supervisor_alpha": self.sup.alpha if self.sup else float("nan"),
                # mean log π of the last update's batch: α·log π is the entropy term of each step's soft reward
                "task_log_pi": -tu.get("entropy", float("nan")),
                "supervisor_log_pi": -su.get("entropy", float("nan")),
                "lambda": self.task.lambda_ if self.task.constrained else float("nan"),
                "task_critic_loss": tu.get("critic_loss", float("nan")),
                "supervisor_critic_loss": su.get("critic_loss", float("nan")),
                "shield_fallbacks": self.totals["fallbacks"],
                "shield_solve_ms_median": float(np.median(st)) if len(st) else float("nan"),
                "shield_solve_ms_p99": float(np.percentile(st, 99)) if len(st) else float("nan"),
                "steps_per_s": rate, "wall_s": self._wall_before + now - self._wall0}

    # ----- files --------------------------------------------------------------------------------
    def run_info(self) -> dict:
        """What the run is: method, env, seed, full config and the code that trained it. A resumed
        run lists every session's code version and the step it started from (`sessions`)."""
        return {"method": self.tcfg.method, "env": self.cfg.world.env, "seed": self.tcfg.seed,
                "code_version": self.code_version, "device": str(self.device),
                "sessions": [dict(x) for x in self.sessions], "python": platform.python_version(),
                "torch": torch.__version__, "config": self.cfg.to_dict(),
                "train": dataclasses.asdict(self.tcfg)}

    def _path(self, name: str) -> str:
        return os.path.join(self.out_dir, name)

    def _append_metrics(self, row: dict) -> None:
        path = self._path("metrics.csv")
        new = not os.path.exists(path)
        with open(path, "a", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, fieldnames=METRIC_FIELDS)
            if new:
                w.writeheader()
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
            f.flush()

    def policy_metadata(self, agent: str) -> dict:
        return {"layout": spaces.layout(self.cfg, agent, with_goal=self.sup_goal and agent == "supervisor"),
                "method": self.tcfg.method, "env": self.cfg.world.env, "seed": self.tcfg.seed,
                "steps": self.step, "code_version": self.code_version,
                "training_config": json.dumps(self.run_info(), default=str)}

    def save_policies(self, folder: str | None = None) -> None:
        folder = folder or self.out_dir
        self.task.save_policy(os.path.join(folder, "task.pt"), self.policy_metadata("task"))
        if self.sup is not None:
            self.sup.save_policy(os.path.join(folder, "supervisor.pt"), self.policy_metadata("supervisor"))
        write_manifest(folder)

    def checkpoint_state(self) -> dict:
        st = self._state
        loop = None
        if st is not None:
            res = st["res"]
            loop = {"res": {f.name: (getattr(res, f.name).tolist() if isinstance(getattr(res, f.name), np.ndarray)
                                     else getattr(res, f.name)) for f in dataclasses.fields(res)},
                    "a_prev": st["a_prev"].tolist(), "task_return": st["task_return"],
                    "sup_return": st["sup_return"], "cost": st["cost"],
                    "pending_sup": None if st["pending_sup"] is None else
                    {"obs": st["pending_sup"]["obs"].tolist(), "act": np.asarray(st["pending_sup"]["act"]).tolist(),
                     "reward": st["pending_sup"]["reward"]}}
        return {
            "format": "dynshield_checkpoint", "version": 1, "run": json.dumps(self.run_info(), default=str),
            "step": self.step, "episodes": self.episodes, "totals": dict(self.totals),
            "recent": {k: list(v) for k, v in self.recent.items()},
            "task": self.task.state_dict(), "task_buf": self.task_buf.state_dict(),
            "sup": self.sup.state_dict() if self.sup is not None else None,
            "sup_buf": self.sup_buf.state_dict() if self.sup_buf is not None else None,  # an empty buffer is falsy
            "world": self.world.state_dict(), "rng": self.rng.bit_generator.state, "loop": loop,
            "wall_s": self._wall_before + time.monotonic() - self._wall0,
        }

    def save_checkpoint(self) -> None:
        """checkpoint.pt and the policy files, each written atomically (a kill leaves the old or the new)."""
        atomic_torch_save(self.checkpoint_state(), self._path("checkpoint.pt"))
        self.save_policies()
        self._wall_checkpoint = time.monotonic()

    def load_checkpoint(self, path: str) -> None:
        ck = torch.load(path, weights_only=True, map_location="cpu")  # a GPU run's checkpoint loads anywhere
        if not isinstance(ck, dict) or ck.get("format") != "dynshield_checkpoint":
            raise ValueError(f"{path}: not a dynshield checkpoint")
        run = json.loads(ck["run"])
        # older checkpoints have no session list: their one known version is the saving session's
        self.sessions = [dict(x) for x in run.get("sessions") or
                         [{"code_version": run.get("code_version"), "from_step": 0}]]
        for key, mine in (("method", self.tcfg.method), ("env", self.cfg.world.env), ("seed", self.tcfg.seed)):
            if run[key] != mine:
                raise ValueError(f"{path}: checkpoint {key} is {run[key]!r}; this run is {mine!r}")
        self.step, self.episodes = int(ck["step"]), int(ck["episodes"])
        self.totals = dict(ck["totals"])
        for k, v in ck["recent"].items():
            self.recent[k].clear()
            self.recent[k].extend(v)
        self.task.load_state_dict(ck["task"])
        self.task_buf.load_state_dict(ck["task_buf"])
        if self.sup is not None:
            self.sup.load_state_dict(ck["sup"])
            self.sup_buf.load_state_dict(ck["sup_buf"])
        self.world.load_state_dict(ck["world"])
        self.rng.bit_generator.state = ck["rng"]
        self._wall_before = float(ck["wall_s"])
        self._wall_prev = (time.monotonic(), self.step)
        loop = ck["loop"]
        if loop is None:
            self._state = None
        else:
            from .world import StepResult  # noqa: PLC0415

            r = dict(loop["res"])
            for k in ("ranges", "pose", "velocity", "goal"):
                r[k] = np.array(r[k], dtype=np.float64)
            res = StepResult(**r)
            scan01, sectors = self._observe(res)
            ps = loop["pending_sup"]
            self._state = {"res": res, "scan01": scan01, "sectors": sectors, "a_prev": np.array(loop["a_prev"]),
                           "task_return": loop["task_return"], "sup_return": loop["sup_return"],
                           "cost": loop["cost"], "episode_events": [],
                           "pending_sup": None if ps is None else
                           {"obs": np.array(ps["obs"], dtype=np.float32), "act": np.array(ps["act"]),
                            "reward": ps["reward"]}}
            if self.sink is not None:  # the recording of the interrupted episode starts anew here
                self.sink.begin_episode(self.world.episode, self.step)

    # ----- the run ------------------------------------------------------------------------------
    def start(self, resume: bool = False) -> None:
        """Open the run folder: fresh, or (with `resume`) continue from its checkpoint.pt. A fresh run
        checkpoints at step 0, so that it can be resumed from its first second on."""
        if self.out_dir is None:
            raise ValueError("Trainer needs out_dir to run")
        os.makedirs(self.out_dir, exist_ok=True)
        ck = self._path("checkpoint.pt")
        fresh = not (resume and os.path.exists(ck))
        if not fresh:
            self.load_checkpoint(ck)
            self._truncate_metrics(self.step)
        elif os.path.exists(self._path("metrics.csv")):
            if resume:
                raise FileExistsError(f"{self.out_dir} holds a run without checkpoint.pt (it stopped before its first "
                                      "checkpoint): nothing to resume; use a new folder or delete this one")
            raise FileExistsError(f"{self.out_dir} already holds a run; pass --resume to continue it or use a new folder")
        self.sessions.append({"code_version": self.code_version, "from_step": self.step})
        atomic_write_text(self._path("config.json"), json.dumps(self.run_info(), indent=2, default=str))
        if fresh:
            self.save_checkpoint()
        self._wall_checkpoint = time.monotonic()

    def request_stop(self, reason: str = "stop requested") -> None:
        """Make advance() return after the env step in progress; train_to() then checkpoints. Safe to
        call from a signal handler (it only sets a flag)."""
        self.stop_requested = reason

    def advance(self, n: int, progress: Callable[[dict], None] | None = None,
                on_step: Callable[[int], None] | None = None) -> dict | None:
        """Up to `n` env steps (never past total_steps, none after request_stop()) with metrics rows
        and checkpoints: every checkpoint_every steps, and at the first step that ends
        checkpoint_every_s of wall time after the last checkpoint. `progress(row)` gets each metrics
        row, `on_step(step)` is called after every env step."""
        t = self.tcfg
        end = min(t.total_steps, self.step + n)
        row = None
        while self.step < end and self.stop_requested is None:
            self.train_step()
            if self.step % t.metrics_every == 0 or self.step == t.total_steps:
                row = self.metrics()
                self._append_metrics(row)
                if progress:
                    progress(row)
            if (t.checkpoint_every and self.step % t.checkpoint_every == 0) or \
                    (t.checkpoint_every_s and time.monotonic() - self._wall_checkpoint >= t.checkpoint_every_s):
                self.save_checkpoint()
            if on_step:
                on_step(self.step)
        return row

    @property
    def done(self) -> bool:
        return self.step >= self.tcfg.total_steps

    def run(self, resume: bool = False, progress: Callable[[dict], None] | None = None,
            stop_at: int | None = None) -> dict | None:
        """Train until total_steps (or `stop_at`), then checkpoint. With `resume`, continue."""
        self.start(resume)
        return self.train_to(stop_at, progress)

    def train_to(self, stop_at: int | None = None, progress: Callable[[dict], None] | None = None,
                 on_step: Callable[[int], None] | None = None) -> dict | None:
        """After start(): train until total_steps (or `stop_at`), then checkpoint and return the last
        metrics row. After request_stop(): checkpoint where it stopped, write no extra metrics row (a
        resumed run writes the rows an uninterrupted one would) and return the last row written, if any."""
        row = self.advance((stop_at or self.tcfg.total_steps) - self.step, progress, on_step)
        if self.stop_requested is not None:
            self.save_checkpoint()
            return row
        if row is None or row["step"] != self.step:
            row = self.metrics()
            self._append_metrics(row)
        self.save_checkpoint()
        return row

    def _truncate_metrics(self, step: int) -> None:
        """Drop metric rows written after the checkpoint (they will be produced again)."""
        path = self._path("metrics.csv")
        if not os.path.exists(path):
            return
        with open(path, newline="", encoding="utf-8") as f:
            rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
        tmp = path + ".tmp"
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.DictWriter(f, fieldnames=METRIC_FIELDS)
            w.writeheader()
            w.writerows(rows)
        os.replace(tmp, path)

    def close(self) -> None:
        self.world.close()


def make_trainer(method: str, env: str, seed: int = 0, steps: int | None = None, out_dir: str | None = None,
                 config_files: list[str] | None = None, sink: EpisodeSink | None = None,
                 **train_overrides: Any) -> Trainer:
    """Trainer from the config files (default: config/sim.yaml, shield.yaml, train.yaml)."""
    check_method(method)
    if env not in core_config.ENVIRONMENTS:
        raise ValueError(f"env={env!r}: expected one of {list(core_config.ENVIRONMENTS)}")
    cfg = core_config.load_config(*config_files) if config_files else core_config.default_config()
    cfg = core_config.from_dict({"world": {"env": env}}, cfg)
    tcfg = train_config_from(cfg, method=method, seed=seed, total_steps=steps, **train_overrides)
    return Trainer(cfg, tcfg, out_dir, sink)
