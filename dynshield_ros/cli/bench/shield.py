"""`dynshield bench shield`: speed of the shields in closed loop and agreement with IPOPT.

Closed loop (as in use): the robot drives among M world obstacle points with the shield's action;
each point is re-drawn 0.3–5 m away when it leaves that ring; a_RL and the supervisor's action
follow a random walk in [-1, 1]. The shield is warm started from its previous plan. The IPOPT
reference (CasADi nlpsol, tol 1e-10) is timed, after the loop, on every k-th of the same problems, one start (speed
baseline: `speedup_vs_ipopt_one_start`) and multi-start (the optimum: `speedup_vs_ipopt_reference`).
Agreement: independent random problems (issue 3 item 2), cold shield vs multi-start reference.
The tuned shield is timed in closed loop too (and its IPOPT backend, `tuned_ipopt`), and checked
cold against the reference's hard-constraint solve on random problems with obstacles 0.3–5 m and
0.25–1.2 m (`tuned_agreement`: constraint violations, statuses, cost gaps, IPOPT rescues).
The 1-minute load average at start and end is recorded (the development machine is shared).
Last printed line: one JSON object.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

from ...core.config import default_config, from_dict
from ...core.spaces import action_to_velocity, supervisor_action_to_weights
from .. import json_line, progress_bar
from . import run_record


def _closed_loop_problems(cfg, n: int, seed: int):
    """Generator state for closed-loop problems; yields (a_rl, obstacles_base, weights, world)."""
    rng = np.random.default_rng(seed)
    M = cfg.lidar.n_sectors
    pose = np.zeros(3)
    world = np.zeros((M, 2))
    alive = np.zeros(M, dtype=bool)
    a_scaled = np.zeros(2)
    sup = np.zeros(2 + M)

    def to_base(pw):
        c, s = math.cos(pose[2]), math.sin(pose[2])
        d = pw - pose[:2]
        return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)

    for _ in range(n):
        ob = to_base(world)
        r = np.linalg.norm(ob, axis=1)
        redraw = ~alive | (r < 0.3) | (r > 5.0)
        for j in np.flatnonzero(redraw):
            d, b = rng.uniform(0.3, 5.0), rng.uniform(-math.pi, math.pi) + pose[2]
            world[j] = pose[:2] + d * np.array([math.cos(b), math.sin(b)])
            alive[j] = True
        a_scaled = np.clip(0.8 * a_scaled + 0.5 * rng.normal(size=2), -1, 1)
        sup = np.clip(0.8 * sup + 0.5 * rng.normal(size=2 + M), -1, 1)
        applied = yield action_to_velocity(a_scaled, cfg), to_base(world), supervisor_action_to_weights(sup, cfg)
        v, w = applied
        dt = cfg.robot.dt_s
        pose = pose + dt * np.array([v * math.cos(pose[2]), v * math.sin(pose[2]), w])


def _stats(times_s) -> dict:
    t = np.asarray(times_s) * 1e3
    return {"median_ms": round(float(np.median(t)), 4), "p99_ms": round(float(np.percentile(t, 99)), 4),
            "max_ms": round(float(np.max(t)), 4), "n": int(t.size)}


def _run_closed_loop(shield, cfg, n: int, seed: int, weights: bool, ref=None, ref_every: int = 0, what: str = ""):
    """Closed-loop timing; every `ref_every`-th problem is kept and the IPOPT reference is timed on
    those afterwards (interleaving IPOPT would evict the shield's code and data from the caches)."""
    gen = _closed_loop_problems(cfg, n, seed)
    prob = next(gen)
    times, fallbacks, kept, iters = [], 0, [], []
    # redrawn once a second: the loop times sub-millisecond solves
    with progress_bar(n, f"{what} closed loop", "problem", mininterval_s=1.0) as bar:
        for i in range(n):
            a, o, w = prob
            res = shield.solve(a, o, w) if weights else shield.solve(a, o)
            times.append(res.solve_time_s)
            iters.append(res.info.get("total_iterations", res.iterations))
            fallbacks += res.status != "optimal"
            if ref is not None and ref_every and i % ref_every == 0:
                kept.append(prob)
            bar.update()
            try:
                prob = gen.send(res.action)
            except StopIteration:
                break
    ref_once, ref_multi = [], []
    if kept:
        with progress_bar(len(kept), f"{what} IPOPT timing", "problem") as bar:
            for a, o, w in kept:
                t0 = time.perf_counter()
                ref.solve_dynamic_once(a, o, w)
                ref_once.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                ref.solve_dynamic(a, o, w)
                ref_multi.append(time.perf_counter() - t0)
                bar.update()
    out = {**_stats(times), "fallbacks": fallbacks, "iterations_median": float(np.median(iters)),
           "refused_plans": getattr(shield, "refused", 0)}
    return out, ref_once, ref_multi


def _agreement(shield, ref, cfg, n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    s, r, M = cfg.shield, cfg.robot, cfg.lidar.n_sectors
    within, worse1, worst, misses = 0, 0, 0.0, []
    for i in progress_bar(n, "dynamic agreement with the IPOPT reference", "problem", iterable=range(n)):
        a = np.array([rng.uniform(r.v_min_mps, r.v_max_mps), rng.uniform(-r.omega_max_radps, r.omega_max_radps)])
        r0 = np.exp(rng.uniform(math.log(s.r0_min), math.log(s.r0_max), 2))
        d, b = rng.uniform(0.3, 5.0, M), rng.uniform(-math.pi, math.pi, M)
        o = np.stack([d * np.cos(b), d * np.sin(b)], axis=1)
        w = np.concatenate([r0, rng.uniform(s.w_min, s.w_max, M)])
        shield.reset()
        j = shield.solve(a, o, w).cost
        j_ref, _ = ref.solve_dynamic(a, o, w)
        gap = j - j_ref
        ok = gap <= 1e-4 * (1 + abs(j_ref))
        within += ok
        worse1 += gap > 0.01 * abs(j_ref)
        worst = max(worst, gap / abs(j_ref))
        if not ok:
            misses.append({"problem": i, "rel_gap": round(gap / abs(j_ref), 6)})
    return {"n": n, "within_1e-4_rate": round(within / n, 5), "worse_than_1pct": worse1,
            "worst_rel_gap": round(worst, 6), "misses": misses[:20]}


def _tuned_agreement(shield, ref, cfg, n: int, seed: int, d_range=(0.3, 5.0)) -> dict:
    """Cold tuned shield vs the multi-start hard-constraint IPOPT reference on random problems."""
    rng = np.random.default_rng(seed)
    r, M = cfg.robot, cfg.lidar.n_sectors
    from ...core.shield import tuned_violation  # noqa: PLC0415
    feasible = within = worse1 = viol_1e3 = not_optimal = infeasible_fallback = 0
    worst, worst_viol, misses = 0.0, 0.0, []
    rescues0 = getattr(shield, "rescues", 0)
    for i in progress_bar(n, f"tuned agreement, obstacles {d_range[0]}-{d_range[1]} m", "problem", iterable=range(n)):
        a = np.array([rng.uniform(r.v_min_mps, r.v_max_mps), rng.uniform(-r.omega_max_radps, r.omega_max_radps)])
        d, b = rng.uniform(*d_range, M), rng.uniform(-math.pi, math.pi, M)
        o = np.stack([d * np.cos(b), d * np.sin(b)], axis=1)
        shield.reset()
        res = shield.solve(a, o)
        j_ref, plan_ref = ref.solve_tuned(a, o)
        if plan_ref is None:
            infeasible_fallback += res.status == "fallback" and res.reason.startswith("infeasible")
            continue
        feasible += 1
        v = tuned_violation(res.trajectory, o, cfg)
        worst_viol = max(worst_viol, v)
        viol_1e3 += v > 1e-3
        not_optimal += res.status != "optimal"
        gap = res.cost - j_ref
        ok = gap <= 1e-4 * (1 + abs(j_ref))
        within += ok
        worse1 += gap > 0.01 * abs(j_ref) + 1e-4
        worst = max(worst, gap / (1 + abs(j_ref)))
        if not ok:
            misses.append({"problem": i, "gap": round(gap, 8), "j_ref": round(j_ref, 6)})
    return {"n": n, "obstacle_range_m": list(d_range), "reference_feasible": feasible,
            "violation_over_1e-3": viol_1e3, "worst_violation_m": worst_viol, "not_optimal_status": not_optimal,
            "within_1e-4_rate": round(within / max(feasible, 1), 5), "worse_than_1pct": worse1,
            "worst_gap_over_1_plus_jref": float(f"{worst:.3g}"), "reference_infeasible": n - feasible,
            "infeasible_with_fallback_status": infeasible_fallback,
            "ipopt_rescues": getattr(shield, "rescues", 0) - rescues0, "misses": misses[:20]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dynshield bench shield", description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=2000, help="closed-loop problems per shield and horizon")
    p.add_argument("--n-agree", type=int, default=2000, help="random problems for the agreement check (0: skip)")
    p.add_argument("--n-tuned", type=int, default=300, help="closed-loop problems for the tuned shield")
    p.add_argument("--n-tuned-ipopt", type=int, default=100,
                   help="closed-loop problems for the tuned shield's IPOPT backend (0: skip)")
    p.add_argument("--n-agree-tuned", type=int, default=300,
                   help="random problems for the tuned shield's check against the reference, per obstacle range (0: skip)")
    p.add_argument("--ref-every", type=int, default=20, help="time the IPOPT reference on every k-th problem")
    p.add_argument("--horizons", type=int, nargs="+", default=[10, 20])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--node-ticks", type=int, default=1000, help="ticks of the in-node latency measurement (0: skip)")
    args = p.parse_args(argv)
    from ...core.shield import DynamicShield, IpoptReference, TunedShield  # noqa: PLC0415

    base = default_config()
    out = {"bench": "shield", **run_record(),
           "solver": "multi-start projected Newton + stop/go polish, loop in compiled C",
           "tuned_solver": "multi-start primal log-barrier on the elastic OCP, projected Newton, loop in compiled C; "
                           "'tuned_ipopt' = the IPOPT backend (elastic NLP, 3 starts)",
           "reference": "IPOPT (CasADi nlpsol, SX, tol 1e-10); 'ipopt_one_start' = one solve from a_RL held, "
                        "'ipopt_reference_multistart' = best of 16 arcs + 8 random starts (the agreement reference)"}
    for T in args.horizons:
        cfg = from_dict({"shield": {"horizon": T}}, base)
        print(f"T={T}: building the shields and the IPOPT reference (the first build compiles C, minutes)",
              file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        dyn = DynamicShield(cfg)
        build_s = time.perf_counter() - t0
        ref = IpoptReference(cfg)
        d_stats, once, multi = _run_closed_loop(dyn, cfg, args.n, args.seed, True, ref, args.ref_every, f"T={T} dynamic")
        t0 = time.perf_counter()
        tuned = TunedShield(cfg)
        t_build_s = time.perf_counter() - t0
        t_stats, _, _ = _run_closed_loop(tuned, cfg, args.n_tuned, args.seed, False, what=f"T={T} tuned")
        t_stats = {**t_stats, "backend": tuned.backend, "starts": tuned.K, "ipopt_rescues": tuned.rescues,
                   "build_s": round(t_build_s, 2)}
        entry = {"dynamic": {**d_stats, "backend": dyn.backend, "starts": dyn.K, "polish_rounds": dyn.n_polish,
                             "build_s": round(build_s, 2)},
                 "tuned": t_stats, "ipopt_one_start": _stats(once), "ipopt_reference_multistart": _stats(multi)}
        entry["speedup_vs_ipopt_one_start"] = round(entry["ipopt_one_start"]["median_ms"] / d_stats["median_ms"], 2)
        entry["speedup_vs_ipopt_reference"] = round(
            entry["ipopt_reference_multistart"]["median_ms"] / d_stats["median_ms"], 2)
        if args.n_tuned_ipopt > 0:
            tuned_ipopt = TunedShield(cfg, backend="ipopt")
            entry["tuned_ipopt"], _, _ = _run_closed_loop(tuned_ipopt, cfg, args.n_tuned_ipopt, args.seed, False,
                                                          what=f"T={T} tuned (IPOPT backend)")
            entry["tuned_speedup_vs_ipopt"] = round(entry["tuned_ipopt"]["median_ms"] / t_stats["median_ms"], 2)
        if args.n_agree_tuned > 0:
            entry["tuned_agreement"] = [_tuned_agreement(tuned, ref, cfg, args.n_agree_tuned, args.seed + 2),
                                        _tuned_agreement(tuned, ref, cfg, args.n_agree_tuned, args.seed + 3, (0.25, 1.2))]
        if T == args.horizons[0] and args.n_agree > 0:
            entry["agreement"] = _agreement(dyn, ref, cfg, args.n_agree, args.seed + 1)
        out[f"T{T}"] = entry
        print(f"T={T}: {json.dumps(entry)}", flush=True)
    out["load_avg_1min_end"] = round(os.getloadavg()[0], 2)
    if args.node_ticks > 0:  # issue 3 item 7: scan callback → /cmd_vel publish inside shield_node
        from ...nodes.shield_node import measure_node_latency  # noqa: PLC0415

        print(f"in-node latency: {args.node_ticks} ticks through shield_node", file=sys.stderr, flush=True)
        out["in_node_latency"] = measure_node_latency(n=args.node_ticks, mode="dynamic", seed=args.seed)
        print(f"in-node latency: {json.dumps(out['in_node_latency'])}", flush=True)
    print(json_line(out))
    return 0
