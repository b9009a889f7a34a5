"""SAC family: the fast update against a plain reference, the pieces of the maths, λ bookkeeping,
checkpoints and policy files, and evidence that it learns (two small numpy tasks)."""
import io
import math
import os

import numpy as np
import pytest
import torch

from dynshield_ros.cli.bench.sac import PlainSAC
from dynshield_ros.core.config import Config
from dynshield_ros.core.replay import ReplayBuffer
from dynshield_ros.core.sac import (
    Actor,
    Agent,
    FusedAdam,
    SACConfig,
    load_policy,
    lr_factor,
)
from dynshield_ros.core.spaces import layout

torch.set_num_threads(1)  # the tests run in parallel workers on a 2-core machine


def _random_buffer(obs_dim, act_dim, n=500, seed=0):
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(n, obs_dim, act_dim, seed=seed)
    for _ in range(n):
        buf.add(rng.normal(size=obs_dim), rng.uniform(-1, 1, act_dim), rng.normal(), rng.normal(size=obs_dim),
                rng.random() < 0.2, rng.random() < 0.1, cost=float(rng.random() < 0.3))
    return buf


def _close(a, b, what):
    torch.testing.assert_close(a, b, rtol=2e-5, atol=2e-6, msg=lambda m: f"{what}: {m}")


# ---------------------------------------------------------------- fast update == plain reference
COMPILE = pytest.param(True, marks=pytest.mark.skipif(
    not os.environ.get("DYNSHIELD_TEST_COMPILE"), reason="torch.compile takes ~30 s; set DYNSHIELD_TEST_COMPILE=1"))


@pytest.mark.parametrize("compile_", [False, COMPILE])
@pytest.mark.parametrize("variant", ["sac", "sac_lag", "sac_pid"])
def test_fast_update_matches_plain_reference(variant, compile_):
    obs_dim, act_dim = 7, 3
    cfg = SACConfig(hidden=(32, 24), batch_size=64, lr=1e-3, variant=variant, lambda_init=0.7, compile=compile_)
    agent = Agent(obs_dim, act_dim, cfg, seed=3)
    plain = PlainSAC.from_agent(agent)
    buf = _random_buffer(obs_dim, act_dim)
    gen = torch.Generator().manual_seed(5)
    for step in range(3):
        batch = buf.sample(cfg.batch_size)
        eps = torch.randn(2, cfg.batch_size, act_dim, generator=gen)
        ref = plain.step(batch, eps)
        m = agent._gradient_step(batch, eps)
        fast = dict(zip(Agent.METRICS, m))
        for key in ("critic_loss", "actor_loss", "alpha_loss"):
            _close(fast[key], ref[key], f"step {step} {key}")
        # gradients of the step (the fast path computes critic gradients from the critic loss only)
        k_grads = iter(plain.grads["critic"])
        for k in range(agent.critic.n):
            for w, b in agent.critic.member_linears(k, grad=True):
                _close(w, next(k_grads), f"step {step} critic {k} weight grad")
                _close(b, next(k_grads), f"step {step} critic {k} bias grad")
        fa = [p.grad for p in agent.actor.parameters()]
        pa = plain.grads["actor"]
        for g_fast, g_ref in zip(fa[:-2], pa[:-4]):
            _close(g_fast, g_ref, f"step {step} actor trunk grad")
        _close(fa[-2], torch.cat([pa[-4], pa[-2]]), f"step {step} actor head weight grad")
        _close(fa[-1], torch.cat([pa[-3], pa[-1]]), f"step {step} actor head bias grad")
        _close(agent.log_alpha.grad, plain.grads["log_alpha"], f"step {step} log_alpha grad")
    # parameters after three optimiser and Polyak steps
    again = PlainSAC.from_agent(agent)
    for mine, ref in ((again.qfs, plain.qfs), (again.qf_targets, plain.qf_targets), ([again.actor], [plain.actor])):
        for net_a, net_b in zip(mine, ref):
            for pa_, pb_ in zip(net_a.parameters(), net_b.parameters()):
                _close(pa_, pb_, "parameters after 3 steps")
    _close(agent.log_alpha.detach(), plain.log_alpha.detach(), "log_alpha after 3 steps")


def test_fused_adam_is_torch_adam_and_reads_its_state():
    torch.manual_seed(0)
    mine = [torch.randn(5, 3, requires_grad=True), torch.randn(3, requires_grad=True)]
    ref = [p.detach().clone().requires_grad_(True) for p in mine]
    opt, ref_opt = FusedAdam(mine, lr=3e-3), torch.optim.Adam(ref, lr=3e-3, fused=True)
    for step in range(4):
        grads = [torch.randn_like(p) for p in mine]
        for p, q, g in zip(mine, ref, grads):
            p.grad, q.grad = g.clone(), g.clone()
        opt.param_groups[0]["lr"] = ref_opt.param_groups[0]["lr"] = 3e-3 / (step + 1)
        opt.step()
        ref_opt.step()
        for p, q in zip(mine, ref):
            _close(p.detach(), q.detach(), f"Adam step {step}")
    # a checkpoint written with torch.optim.Adam loads, and continues identically
    other = FusedAdam([p.detach().clone() for p in ref], lr=1.0)
    other.load_state_dict(ref_opt.state_dict())
    assert other.param_groups[0]["lr"] == pytest.approx(3e-3 / 4)
    for p, g in zip(other.params, [torch.ones_like(p) for p in ref]):
        p.grad = g
    for q in ref:
        q.grad = torch.ones_like(q)
    other.step()
    ref_opt.step()
    for p, q in zip(other.params, ref):
        _close(p, q.detach(), "after loading torch.optim.Adam's state")
    # and the other way round: torch.optim.Adam continues from FusedAdam's state
    back = [p.detach().clone().requires_grad_(True) for p in other.params]
    back_opt = torch.optim.Adam(back, lr=1.0, fused=True)
    back_opt.load_state_dict(other.state_dict())
    for p, q in zip(back + other.params, 2 * [torch.full((5, 3), 0.5), torch.full((3,), 0.5)]):
        p.grad = q.clone()
    back_opt.step()
    other.step()
    for p, q in zip(other.params, back):
        _close(p, q.detach(), "torch.optim.Adam after loading FusedAdam's state")
    with pytest.raises(ValueError, match="parameter 0 has shape"):
        FusedAdam([torch.zeros(2, 2), torch.zeros(3)], lr=1.0).load_state_dict(ref_opt.state_dict())
    # a fresh torch optimiser has no per-parameter state yet: it loads as zeros at step 0
    fresh = FusedAdam([torch.ones(3)], lr=1.0)
    fresh.load_state_dict(torch.optim.Adam([torch.zeros(3, requires_grad=True)], lr=0.5).state_dict())
    assert float(fresh.step_count) == 0.0 and fresh.param_groups[0]["lr"] == 0.5
    with pytest.raises(ValueError, match=r"parameters \[0\] have no gradient"):
        fresh.step()


def test_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    actor = Actor(5, 2, (16,), -5.0, 2.0)
    obs, eps = torch.randn(100, 5), torch.randn(100, 2)
    a, log_prob = actor.sample(obs, eps)
    mean, log_std = actor(obs)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()), [torch.distributions.TanhTransform()])
    u = mean + log_std.exp() * eps
    ref = torch.distributions.Normal(mean, log_std.exp()).log_prob(u).sum(-1) \
        - torch.log(1 - torch.tanh(u) ** 2).sum(-1)
    torch.testing.assert_close(log_prob, ref, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(log_prob, dist.log_prob(a.clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1), rtol=1e-3, atol=1e-3)
    assert a.abs().max() <= 1.0


def test_terminations_stop_bootstrapping_and_truncations_do_not():
    agent = Agent(4, 2, SACConfig(hidden=(16, 16), batch_size=32, gamma=0.9), seed=0)
    b = _random_buffer(4, 2, 64).sample(32)
    eps = torch.zeros(2, 32, 2)
    alpha = torch.tensor(1.0)
    q = agent.critic(b["obs"], b["act"])
    done = dict(b, terminated=torch.ones(32))
    loss_done, _ = agent._critic_loss(done, eps[0], alpha)
    _close(loss_done, (q - b["reward"]).pow(2).mean(1).sum(), "terminated: target is the reward")
    live = dict(b, terminated=torch.zeros(32))
    flipped = dict(live, truncated=1.0 - live["truncated"])
    _close(agent._critic_loss(live, eps[0], alpha)[0], agent._critic_loss(flipped, eps[0], alpha)[0],
           "truncation must not change the target")
    assert not torch.allclose(agent._critic_loss(live, eps[0], alpha)[0], loss_done)


def test_act_shapes_range_and_determinism():
    agent = Agent(6, 3, SACConfig(hidden=(16, 16)), seed=1)
    single, batch = np.zeros(6, np.float32), np.random.default_rng(0).normal(size=(10, 6)).astype(np.float32)
    assert agent.act(single).shape == (3,) and agent.act(batch).shape == (10, 3)
    a = agent.act(batch * 100)
    assert a.dtype == np.float32 and np.all(np.abs(a) <= 1.0)
    np.testing.assert_array_equal(agent.act(batch, deterministic=True), agent.act(batch, deterministic=True))
    np.testing.assert_allclose(agent.act(batch[3], deterministic=True), agent.act(batch, deterministic=True)[3], atol=1e-6)
    assert not np.allclose(agent.act(batch), agent.act(batch))


def test_update_metrics_and_lr_schedule():
    cfg = SACConfig(hidden=(16, 16), batch_size=16, lr=1e-3, lr_schedule="linear", lr_final_fraction=0.1,
                    total_updates=10, variant="sac_lag")
    agent = Agent(4, 2, cfg)
    buf = _random_buffer(4, 2, 50)
    m = agent.update(buf, gradient_steps=4)
    assert {"critic_loss", "actor_loss", "alpha", "alpha_loss", "entropy", "q", "cost_q", "lambda", "lr"} <= set(m)
    assert all(isinstance(v, float) and math.isfinite(v) for v in m.values())
    assert m["lr"] == pytest.approx(1e-3 * (1 - 0.9 * 3 / 10))
    agent.update(buf, gradient_steps=20)
    assert agent.updates == 24
    assert agent.actor_opt.param_groups[0]["lr"] == pytest.approx(1e-4)
    assert agent.critic_opt.param_groups[0]["lr"] == pytest.approx(1e-4)
    cos = SACConfig(lr_schedule="cosine", lr_final_fraction=0.2, total_updates=100)
    assert lr_factor(cos, 0) == 1.0 and lr_factor(cos, 50) == pytest.approx(0.6) and lr_factor(cos, 500) == pytest.approx(0.2)
    assert lr_factor(SACConfig(), 10 ** 9) == 1.0


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="variant"):
        SACConfig(variant="ppo")
    with pytest.raises(ValueError, match="total_updates"):
        SACConfig(lr_schedule="cosine")
    with pytest.raises(ValueError, match="unknown key 'lr_rate'"):
        SACConfig.from_dict({"lr_rate": 1.0})
    assert SACConfig.from_dict({"hidden": [64, 64]}).hidden == (64, 64)


# ---------------------------------------------------------------- λ bookkeeping
def test_lagrangian_lambda_follows_cost_excess_and_stays_nonnegative():
    agent = Agent(3, 1, SACConfig(hidden=(8,), variant="sac_lag", cost_limit=1.0, lambda_lr=0.1))
    for _ in range(5):
        agent.end_episode(3.0)
    assert agent.lambda_ == pytest.approx(0.5, abs=0.02)  # Adam: ≈ lr per step
    for _ in range(40):
        agent.end_episode(0.0)
    assert agent.lambda_ == 0.0
    sac = Agent(3, 1, SACConfig(hidden=(8,)))
    sac.end_episode(10.0)
    assert sac.lambda_ == 0.0


def test_pid_lambda_integral_antiwindup_and_delayed_derivative():
    cfg = SACConfig(hidden=(8,), variant="sac_pid", cost_limit=1.0, pid_kp=0.0, pid_ki=0.1, pid_kd=0.0,
                    lambda_max=2.0)
    agent = Agent(3, 1, cfg)
    for _ in range(100):
        agent.end_episode(5.0)
    assert agent.pid["integral"] == 2.0 and agent.lambda_ == 2.0  # clamped at lambda_max
    for _ in range(100):
        agent.end_episode(0.0)
    assert agent.pid["integral"] == 0.0 and agent.lambda_ == 0.0  # and at 0
    # derivative: only a rising cost over the delay window pushes λ
    d = Agent(3, 1, SACConfig(hidden=(8,), variant="sac_pid", cost_limit=100.0, pid_kp=0.0, pid_ki=0.0,
                              pid_kd=1.0, pid_d_delay=3, pid_delta_d_ema_alpha=0.0))
    lams = []
    for c in (0.0, 0.0, 0.0, 4.0, 4.0, 4.0, 4.0, 0.0):
        d.end_episode(c)
        lams.append(d.lambda_)
    assert lams[:3] == [0.0] * 3 and lams[3] == 4.0 and lams[5] == 4.0 and lams[6] == 0.0 and lams[7] == 0.0


# ---------------------------------------------------------------- checkpoints and policy files
def test_checkpoint_resumes_bit_for_bit():
    cfg = SACConfig(hidden=(16, 16), batch_size=16, variant="sac_pid")
    buf = _random_buffer(4, 2, 100)
    a = Agent(4, 2, cfg, seed=2)
    a.update(buf, 3)
    a.end_episode(2.0)
    f = io.BytesIO()
    torch.save({"agent": a.state_dict(), "buffer": buf.state_dict()}, f)
    f.seek(0)
    state = torch.load(f, weights_only=True)
    b, buf_b = Agent(4, 2, cfg, seed=77), ReplayBuffer(100, 4, 2)
    b.load_state_dict(state["agent"])
    buf_b.load_state_dict(state["buffer"])
    ma, mb = a.update(buf, 3), b.update(buf_b, 3)
    assert ma == mb
    for pa, pb in zip(a.actor.parameters(), b.actor.parameters()):
        assert torch.equal(pa, pb)
    np.testing.assert_array_equal(a.act(np.ones(4)), b.act(np.ones(4)))
    with pytest.raises(ValueError, match="variant"):
        Agent(4, 2, SACConfig(hidden=(16, 16))).load_state_dict(a.state_dict())


def test_policy_file_roundtrip_and_layout_check(tmp_path):
    cfg = Config()
    lay = layout(cfg, "task")
    agent = Agent(lay["obs_dim"], lay["act_dim"], SACConfig(hidden=(32, 32)), seed=4)
    path = str(tmp_path / "policies" / "env1" / "sac" / "task.pt")
    meta = {"layout": lay, "method": "sac", "env": "env1", "seed": 4, "steps": 123, "train": {"x": [1, 2]}}
    agent.save_policy(path, meta)
    assert os.listdir(os.path.dirname(path)) == ["task.pt"]  # no temp file left behind
    pol = load_policy(path, expected_layout=lay)
    obs = np.random.default_rng(0).random((5, lay["obs_dim"]), dtype=np.float32)
    np.testing.assert_allclose(pol.act(obs), agent.act(obs, deterministic=True), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(pol.act(obs[0]), pol.act(obs)[0], rtol=1e-6, atol=1e-7)
    assert pol.act(obs[0]).shape == (2,) and pol.metadata["steps"] == 123 and pol.layout == lay
    assert not any(p.requires_grad for p in pol.actor.parameters())
    sup = layout(cfg, "supervisor")
    with pytest.raises(ValueError, match="'agent'"):
        load_policy(path, expected_layout=sup)
    other = dict(lay, n_beams=64)
    with pytest.raises(ValueError, match="'n_beams' is 100"):
        load_policy(path, expected_layout=other)
    with pytest.raises(ValueError, match="obs has 3 values"):
        pol.act(np.zeros(3))


def test_policy_file_rejects_unloadable_metadata_and_keeps_old_file(tmp_path):
    agent = Agent(4, 2, SACConfig(hidden=(8,)))
    path = str(tmp_path / "p.pt")
    agent.save_policy(path, {"layout": {"obs_dim": 4}})
    with pytest.raises(Exception):
        agent.save_policy(path, {"layout": {"obs_dim": 4}, "bad": object()})
    assert load_policy(path).metadata == {"layout": {"obs_dim": 4}}
    assert os.listdir(tmp_path) == ["p.pt"]


# ---------------------------------------------------------------- evidence that it learns
class PointMass:
    """2-D double integrator to the origin: obs (p, v), action = acceleration, reward −‖p‖, 40 steps.
    Reaching and holding the origin needs planning ahead (braking), so bootstrapping must work."""
    horizon = 40

    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)

    def reset(self):
        self.p, self.v, self.t = self.rng.uniform(-1, 1, 2), np.zeros(2), 0
        return self._obs()

    def _obs(self):
        return np.concatenate([self.p, self.v]).astype(np.float32)

    def step(self, a):
        self.v = np.clip(self.v + 0.2 * np.clip(a, -1, 1), -1, 1)
        self.p = self.p + 0.1 * self.v
        self.t += 1
        return self._obs(), -float(np.linalg.norm(self.p)), 0.0, False, self.t >= self.horizon


class CostToy:
    """One action u ∈ [0, 1] per step for 10 steps: reward u, cost u². Unconstrained: u → 1
    (episode cost ≈ 10); with the limit d the best policy is u = √(d/10)."""
    horizon = 10

    def __init__(self, seed):
        self.t = 0

    def reset(self):
        self.t = 0
        return np.array([1.0, 0.0], np.float32)

    def step(self, a):
        u = 0.5 * (float(a[0]) + 1.0)
        self.t += 1
        return np.array([1.0, 0.0], np.float32), u, u * u, False, self.t >= self.horizon


def _train(env, obs_dim, act_dim, cfg, steps, seed=0, random_steps=500):
    agent = Agent(obs_dim, act_dim, cfg, seed=seed)
    buf = ReplayBuffer(steps, obs_dim, act_dim, seed=seed)
    rng = np.random.default_rng(seed)
    obs, ret, cost, costs = env.reset(), 0.0, 0.0, []
    for t in range(steps):
        a = rng.uniform(-1, 1, act_dim).astype(np.float32) if t < random_steps else agent.act(obs)
        nxt, r, c, term, trunc = env.step(a)
        buf.add(obs, a, r, nxt, term, trunc, cost=c)
        ret, cost, obs = ret + r, cost + c, nxt
        if t >= random_steps:
            agent.update(buf, 1)
        if term or trunc:
            agent.end_episode(cost)
            costs.append(cost)
            obs, ret, cost = env.reset(), 0.0, 0.0
    return agent, costs


def _eval_returns(policy, env, episodes=20):
    out = []
    for _ in range(episodes):
        obs, ret, done = env.reset(), 0.0, False
        while not done:
            obs, r, _c, term, trunc = env.step(policy(obs))
            ret += r
            done = term or trunc
        out.append(ret)
    return float(np.mean(out))


def test_sac_solves_point_mass():
    cfg = SACConfig(hidden=(64, 64), batch_size=64, lr=1e-3, gamma=0.95)
    agent, _ = _train(PointMass(0), 4, 2, cfg, steps=4000)
    learned = _eval_returns(lambda o: agent.act(o, deterministic=True), PointMass(1))
    still = _eval_returns(lambda o: np.zeros(2), PointMass(1))
    # still ≈ −31, uniform random ≈ −46, a working SAC ≈ −6 after 4000 steps
    assert learned > -12.0, f"SAC return {learned:.1f} (standing still gives {still:.1f})"


@pytest.mark.parametrize("variant", ["sac", "sac_lag", "sac_pid"])
def test_constrained_variants_hold_the_cost_limit(variant):
    limit = 2.5
    cfg = SACConfig(hidden=(32, 32), batch_size=64, lr=1e-3, gamma=0.9, variant=variant, cost_limit=limit,
                    lambda_lr=0.05)
    agent, costs = _train(CostToy(0), 2, 1, cfg, steps=3000, random_steps=200)
    recent = float(np.mean(costs[-50:]))
    if variant == "sac":
        assert recent > 2.0 * limit, f"unconstrained SAC cost {recent:.2f} should ignore the limit"
    else:
        assert 0.5 * limit < recent < 1.4 * limit, f"{variant}: episode cost {recent:.2f}, limit {limit}"
        assert agent.lambda_ > 0.2
