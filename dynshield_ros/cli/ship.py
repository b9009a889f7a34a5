"""`dynshield ship RUN`: put a finished training run's policy in policies/<env>/<method> and evaluate it.

    dynshield ship runs/env1/ours/0                     # env and method from RUN/config.json
    dynshield ship runs/long/env1/ours/0 --variants     # ours: also the evaluation variants
    dynshield ship RUN --episodes 20 --policies P --results R

RUN's task.pt (and supervisor.pt), metrics.csv and config.json are copied to <policies>/<env>/<method>
with a manifest (SHA-256 of each file). A policy already there that was trained for more steps with
the same shield generation is kept and RUN is not shipped (exit 0, said on stderr); one of another
generation is replaced. The shipped policy is evaluated with
`dynshield evaluate` on --episodes fresh episodes into <results>/eval/<env>_<method>_own.json (its own
shield), for ours and mpc_tuned also _noshield.json; --variants (ours) adds _tuned.json (the tuned
shield) and _own_<variant>.json: default weights in place of the supervisor, two solver starts,
smoothed weights (0.5, 0.8), sampled actions and the first action checked against every scan return
(the robot profile's). Evaluations of a replaced policy (shorter-trained, or of another shield
generation) are kept as <env>_<method><k>k_*.json (k: its trained steps / 1000; <k>k_gen<g>_ for generation g,
also where an evaluation of an earlier policy of as many steps holds the plain name; one never overwrites another).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys

from ..core.manifest import write_manifest
from . import positive_int

POLICY_FILES = ("task.pt", "supervisor.pt", "metrics.csv", "config.json")
NOSHIELD_METHODS = ("ours", "mpc_tuned")
# name -> `dynshield evaluate` arguments of an evaluation variant of a shipped `ours` policy
VARIANTS = {
    "default_weights": ["--supervisor", "default"],
    "nstarts2": ["--set", "shield.n_starts=2", "--set", "shield.n_polish=0"],
    "smooth05": ["--set", "shield.weight_smoothing=0.5"],
    "smooth08": ["--set", "shield.weight_smoothing=0.8"],
    "sampled": ["--stochastic"],
    "scan_check": ["--set", "shield.check_scan_returns=true"],  # as the robot profile runs it
}


class ShipError(ValueError):
    """A run that cannot be shipped (unfinished, no config); the message names the file."""


def run_identity(run: str) -> tuple[str, str, int]:
    """(env, method, trained steps) of a finished run folder; ShipError names what is missing."""
    from .report import policy_steps  # noqa: PLC0415

    if not os.path.isfile(os.path.join(run, "task.pt")):
        raise ShipError(f"{run}: no task.pt (is the run finished?)")
    path = os.path.join(run, "config.json")
    try:
        with open(path, encoding="utf-8") as f:
            info = json.load(f)
        env, method = str(info["env"]), str(info["method"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ShipError(f"{path}: expected the run's config.json with its env and method ({exc})") from None
    steps = policy_steps(run)
    if steps is None:
        raise ShipError(f"{run}: no metrics.csv with a step")
    return env, method, steps


def evaluations(env: str, method: str, variants: bool) -> dict[str, list[str]]:
    """results/eval file stem -> `dynshield evaluate` arguments for a shipped policy."""
    out = {f"{env}_{method}_own": []}
    if method in NOSHIELD_METHODS:
        out[f"{env}_{method}_noshield"] = ["--shield", "none"]
    if variants and method == "ours":
        out[f"{env}_ours_tuned"] = ["--shield", "tuned"]  # the task policy under the pre-tuned shield
        out.update({f"{env}_ours_own_{name}": args for name, args in VARIANTS.items()})
    return out


def ship(run: str, policies: str = "policies", results: str = "results", episodes: int = 100,
         variants: bool = False, log=print) -> str | None:
    """Ship RUN (see the module doc) and evaluate it; returns the policy folder, None when a
    longer-trained policy there was kept."""
    from . import evaluate  # noqa: PLC0415
    from .report import keep_replaced_evaluations, policy_generation, policy_steps  # noqa: PLC0415

    env, method, steps = run_identity(run)
    dst = os.path.join(policies, env, method)
    old = policy_steps(dst) if os.path.isdir(dst) else None
    old_gen, new_gen = policy_generation(dst), policy_generation(run)
    if old is not None and old > steps and old_gen == new_gen:
        log(f"{dst} was trained for {old} steps, {run} for {steps}: {dst} is kept, {run} is not shipped")
        return None
    if old is not None and (old < steps or old_gen != new_gen):
        try:
            kept = keep_replaced_evaluations(results, env, method, dst, old_gen, tag_generation=old_gen != new_gen)
        except (FileExistsError, ValueError) as exc:  # a kept evaluation's name taken; a malformed one
            raise ShipError(str(exc)) from exc
        for a, b in kept:
            log(f"kept the replaced policy's evaluation {a} as {b}")
    os.makedirs(dst, exist_ok=True)
    for name in POLICY_FILES:
        src = os.path.join(run, name)
        if os.path.exists(src):
            tmp = os.path.join(dst, f".{name}.tmp")
            shutil.copy2(src, tmp)
            os.replace(tmp, os.path.join(dst, name))
        elif name == "supervisor.pt" and os.path.exists(os.path.join(dst, name)):
            os.remove(os.path.join(dst, name))  # not the new policy's: it would be loaded with it
    write_manifest(dst)
    log(f"shipped {run} ({steps} steps) to {dst}")
    os.makedirs(os.path.join(results, "eval"), exist_ok=True)
    for stem, extra in evaluations(env, method, variants).items():
        out = os.path.join(results, "eval", f"{stem}.json")
        rc = evaluate.main(["--policy", dst, "--episodes", str(episodes), *extra, "--out", out])
        if rc:
            raise ShipError(f"dynshield evaluate --policy {dst} {' '.join(extra)} exited {rc}")
    return dst


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dynshield ship", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="a finished training run folder (task.pt, metrics.csv, config.json)")
    p.add_argument("--episodes", type=positive_int, default=100, help="evaluation episodes (default 100)")
    p.add_argument("--variants", action="store_true", help="ours: also the evaluation variants")
    p.add_argument("--policies", default="policies", help="where policies/<env>/<method> is (default policies)")
    p.add_argument("--results", default="results", help="evaluations go to <results>/eval (default results)")
    args = p.parse_args(argv)
    try:
        ship(args.run, args.policies, args.results, args.episodes, args.variants,
             log=lambda m: print(m, file=sys.stderr))
    except ShipError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0
