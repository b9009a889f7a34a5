"""`dynshield evaluate --policy policies/env1/ours --episodes 100 [--shield own|none|dynamic|tuned]`

Deterministic evaluation on new episode seeds of any method's policy folder (task.pt, and
supervisor.pt for ours/ours_goal), with the method's own shield by default or another one; with
the dynamic shield, `--supervisor default` replaces the supervisor by the fixed default weights
(shield.default_weights), to see what the learned weights change.
The robot, lidar, world and shield settings are the ones the policy was trained with (its
config.json), then --env and --set SECTION.KEY=VALUE (e.g. --set shield.n_starts=2).
Prints a table and, last, one JSON object; `--out FILE.json` also writes that object to FILE.json
(strict JSON, on one line), `--out FILE.md` the table as Markdown (each via a temporary file and a
rename: an interrupted evaluation leaves the old FILE, never half of one).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from ..core import config as core_config
from ..core import spaces
from . import json_line, kinds_text, parse_sets, positive_int, progress_bar


def trained_config(policy_dir: str):
    """The defaults overlaid with the robot/lidar/world/shield sections of <policy>/config.json."""
    cfg = core_config.default_config()
    path = os.path.join(policy_dir, "config.json")
    if not os.path.exists(path):
        return cfg
    with open(path, encoding="utf-8") as f:
        trained = json.load(f).get("config", {})
    return core_config.from_dict(core_config.typed_sections(trained), cfg)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dynshield evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", required=True, help="folder with task.pt (and supervisor.pt)")
    p.add_argument("--episodes", type=positive_int, default=100)
    p.add_argument("--env", default=None, help="environment (default: the one the policy was trained on)")
    p.add_argument("--shield", default="own", choices=["own", "none", "dynamic", "tuned"])
    p.add_argument("--supervisor", default="policy", choices=["policy", "default"],
                   help="dynamic shield: the weights of supervisor.pt (policy) or the fixed shield.default_weights")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stochastic", action="store_true", help="sample actions instead of the mean")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a robot/lidar/world/shield setting, e.g. shield.n_starts=2")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--out", default=None, metavar="FILE",
                   help="also write the result to FILE: .json the JSON object, .md the table")
    args = p.parse_args(argv)
    from ..core.evaluate import evaluate, method_shield  # noqa: PLC0415
    from ..core.sac import check_policy_layout, load_policy  # noqa: PLC0415

    task_path = os.path.join(args.policy, "task.pt")
    if not os.path.exists(task_path):
        print(f"error: {task_path}: no such file", file=sys.stderr)
        return 2
    sup_path = os.path.join(args.policy, "supervisor.pt")
    try:
        sets = parse_sets(args.set, core_config.SECTIONS)
        cfg = trained_config(args.policy)
        task = load_policy(task_path)
        method, env = task.metadata.get("method", "sac"), args.env or task.metadata.get("env", "env1")
        cfg = core_config.from_dict(sets, core_config.from_dict({"world": {"env": env}}, cfg))
        # the layouts are checked against the config with the overrides: a --set that changes
        # what the policies observe or how their actions scale is an error, not a silent change
        check_policy_layout(task.metadata, spaces.layout(cfg, "task"), task_path)
        mode = method_shield(method) if args.shield == "own" else ("passthrough" if args.shield == "none" else args.shield)
        if args.supervisor == "default" and mode != "dynamic":
            raise ValueError(f"--supervisor default: only with the dynamic shield, not {mode!r}")
        sup_goal = method == "ours_goal"
        sup = None
        if mode == "dynamic" and args.supervisor == "policy" and os.path.exists(sup_path):
            sup = load_policy(sup_path, spaces.layout(cfg, "supervisor", with_goal=sup_goal))
            if spaces.is_first_weight_map(sup.layout):
                print(f"note: {spaces.first_map_note(sup_path, cfg)}", file=sys.stderr)
        if cfg.shield.weight_smoothing and sup is None:
            raise ValueError(f"shield.weight_smoothing={cfg.shield.weight_smoothing}: smooths a supervisor's weights; "
                             f"this evaluation has none (shield {mode!r}, supervisor {args.supervisor!r})")
        if args.out:  # checked before the episodes run, not after
            folder = os.path.dirname(os.path.abspath(args.out))
            if os.path.isdir(args.out) or (os.path.isdir(folder) and not os.access(folder, os.W_OK)):
                raise ValueError(f"--out {args.out}: cannot write a file there; expected a file path in a writable folder")
            if os.path.splitext(args.out)[1] not in (".json", ".md"):
                raise ValueError(f"--out {args.out}: expected a path ending in .json (the JSON object) "
                                 "or .md (the table)")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    with progress_bar(args.episodes, "evaluate", "episode", disable=args.no_progress) as bar:
        r = evaluate(cfg, task, sup, mode, args.episodes, args.seed, sup_sees_goal=sup_goal,
                     deterministic=not args.stochastic, on_episode=lambda n: bar.update(n - bar.n))
    from ..core.config import code_version  # noqa: PLC0415

    r.update(policy=args.policy, method=method, env=env, overrides=args.set, supervisor="policy" if sup else
             ("default weights" if mode == "dynamic" else "none"), trained_steps=task.metadata.get("steps"),
             seed=args.seed, code_version=code_version(), config=cfg.to_dict(),
             weight_map=None if sup is None else ("first generation: [0, w_max], raised to w_min"
                                                  if spaces.is_first_weight_map(sup.layout) else cfg.shield.w_scale))
    keys = ("goals_per_episode", "collisions_per_episode", "success_rate", "stuck_rate", "shield_fallbacks",
            "mean_speed_mps", "turn_reversal_rate", "task_turn_reversal_rate", "r0_jump_rate", "intervention_rate")
    obj = json_line(r)
    kinds = {k: kinds_text(r[field]) for k, field in (("shield_fallbacks", "shield_fallback_kinds"),
                              ("collisions_per_episode", "collision_kinds"))}
    print("\n".join([*(f"{k:>24}: {r[k]:.4g}" + (f" ({kinds[k]})" if kinds.get(k) else "") for k in keys), obj]))
    if args.out:
        from ..core.train import atomic_write_text  # noqa: PLC0415

        if args.out.endswith(".json"):
            text = obj + "\n"
        else:
            text = "\n".join([f"Evaluation of `{args.policy}` ({method}, {env}, shield {mode}, {args.episodes} "
                              f"episodes, seed {args.seed})", "", "| metric | value |", "|---|---|",
                              *(f"| {k} | {r[k]:.4g} |" for k in keys)]) + "\n"
        atomic_write_text(args.out, text)
    return 0
