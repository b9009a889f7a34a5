"""`dynshield report --runs results/runs --out docs/results.md`: the results page, generated.

Everything numeric in the page comes from the runs' metrics.csv and config.json files (and
evaluation JSON files under <results>/eval/*.json, as written by `dynshield evaluate --out FILE`), so
the page regenerates from what is committed under results/. The comparison with the paper's claims
is computed from the same numbers: each claim is checked and reported as agreeing or differing.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from glob import glob

import numpy as np

from ..core.config import ENVIRONMENTS
from ..core.pipeline import METHODS
from . import json_line, kinds_text
from .summary import common_steps, final_rows, summary_markdown

PAPER_STEPS = 1_000_000
PLANNED_SEEDS = ("0", "1", "2")
"""The comparison the page is for: every environment × method × these seeds."""


def _stat(rows: list[dict], key: str) -> float:
    return float(np.mean([float(r[key]) for r in rows]))


def _per_1000(rate) -> str:
    """A per-step rate of an evaluation as per 1,000 steps; blank where the evaluation has none."""
    return f"{1000 * rate:.1f}" if rate is not None and np.isfinite(rate) else ""


def _kinds(e: dict) -> str:
    """An evaluation's collision kinds ("lidar return 10, fallback 1"); blank where it has none counted."""
    kinds = e.get("collision_kinds")
    if kinds is None:
        return ""
    return kinds_text(kinds) or "none"


def _percent(share) -> str:
    return f"{100 * share:.0f}%" if share is not None and np.isfinite(share) else ""


def read_evaluation(path: str) -> dict:
    """An evaluation JSON file as `dynshield evaluate --out FILE` writes it: one JSON object. An
    empty, truncated or malformed file raises ValueError naming it."""
    with open(path, encoding="utf-8") as f:
        try:
            e = json.load(f)
        except ValueError as exc:
            raise ValueError(f"{path}: not an evaluation ({exc})") from exc
    if not isinstance(e, dict):
        raise ValueError(f"{path}: not an evaluation (expected one JSON object)")
    return e


def policy_steps(policy_dir: str) -> int | None:
    """The step a policy folder's metrics.csv ends at (the policy's trained steps); None without one."""
    from .plot import read_metrics  # noqa: PLC0415

    path = os.path.join(policy_dir, "metrics.csv")
    steps = read_metrics(path).get("step", []) if os.path.exists(path) else []
    return int(steps[-1]) if len(steps) else None


def policy_generation(policy_dir: str) -> int | None:
    """The shield generation a policy folder's policy was trained with (its config.json); None without one."""
    try:
        with open(os.path.join(policy_dir, "config.json"), encoding="utf-8") as f:
            return shield_generation(json.load(f).get("config", {}))
    except (OSError, ValueError):
        return None


def replaced(e: dict) -> bool:
    """Whether an evaluation's policy folder now holds another policy than it evaluated: one trained for
    other steps (a longer-trained one), or a second-generation one where the evaluation ran with
    first-generation code (which could not have evaluated it). Unknown (no folder): False."""
    now = policy_steps(e["policy"])
    if e.get("trained_steps") is not None and now is not None and now != int(e["trained_steps"]):
        return True
    return policy_generation(e["policy"]) == 2 and shield_generation(e.get("config", {})) == 1


def policy_label(e: dict) -> str:
    """An evaluation's policy folder, marked where that folder has been replaced since (`replaced`)."""
    return f"{e['policy']} (replaced since)" if replaced(e) else e["policy"]


def keep_replaced_evaluations(results: str, env: str, method: str, policy_dir: str,
                              generation: int | None = None, tag_generation: bool = False) -> list[tuple[str, str]]:
    """Before policy_dir is replaced: rename every <results>/eval/<env>_<method>_*.json that evaluated the
    policy now in it (own shield, none, variants) to <env>_<method><k>k_*.json, k its trained_steps / 1000,
    so that the next evaluations do not overwrite them. `generation` is the replaced policy's shield
    generation: the names are <k>k_gen<generation>_ with `tag_generation` (the new policy is of another
    generation) or where a plain <k>k_ name is taken already (a kept evaluation of an earlier policy of
    as many steps). A name taken either way raises FileExistsError naming it, before anything is moved:
    a kept evaluation is never overwritten. Returns the (old, new) paths."""
    prefix = f"{env}_{method}_"
    mine = []  # (path, trained steps) of the evaluations of the policy in policy_dir
    for path in sorted(glob(os.path.join(results, "eval", prefix + "*.json"))):
        e = read_evaluation(path)  # a malformed one raises ValueError naming it
        if os.path.normpath(e["policy"]) == os.path.normpath(policy_dir) and e.get("trained_steps"):
            mine.append((path, int(e["trained_steps"])))

    def moves(gen: int | None) -> list[tuple[str, str]]:
        tag = f"_gen{gen}" if gen else ""
        return [(path, os.path.join(results, "eval", f"{env}_{method}{steps // 1000}k{tag}_"
                                    + os.path.basename(path)[len(prefix):])) for path, steps in mine]

    plan = moves(generation if tag_generation else None)
    if generation is not None and not tag_generation and any(os.path.exists(new) for _, new in plan):
        plan = moves(generation)
    taken = [new for _, new in plan if os.path.exists(new)]
    if taken:
        raise FileExistsError(f"{taken[0]} exists already: the evaluations of {policy_dir} cannot be kept under "
                         "that name; move it aside first")
    for old, new in plan:
        os.replace(old, new)
    return plan


def _spread(have: dict, key: str, a: str, b: str) -> str:
    """Whether the means of a and b are further apart than their seeds' spread (sum of the sample
    standard deviations), or why that cannot be said."""
    if min(len(have[a]), len(have[b])) < 2:
        return "one seed"
    va, vb = (np.array([float(r[key]) for r in have[m]]) for m in (a, b))
    apart = abs(va.mean() - vb.mean()) > va.std(ddof=1) + vb.std(ddof=1)
    return "beyond the seeds' spread" if apart else "within the seeds' spread"


def _spread_of_best(have: dict, key: str, values: dict, subject: str) -> str:
    """`_spread` for "subject has the highest value": where it is the highest, beyond only if beyond
    every other method; where it is not, beyond if any method above it is beyond."""
    if max(values, key=values.get) == subject:
        rivals, need_all = [m for m in values if m != subject], True
    else:
        rivals, need_all = [m for m in values if values[m] >= values[subject] and m != subject], False
    got = [_spread(have, key, subject, m) for m in rivals]
    beyond = [g == "beyond the seeds' spread" for g in got]
    if beyond and (all(beyond) if need_all else any(beyond)):
        return "beyond the seeds' spread"
    return "within the seeds' spread" if "within the seeds' spread" in got else "one seed"


def claims(data: dict) -> list[tuple[str, str, bool | None, str, str]]:
    """(env, claim, holds?, the numbers, seeds) for the paper's claims that the data can test; seeds:
    whether the deciding difference is beyond the seeds' spread (`_spread`)."""
    out = []
    for env in sorted({e for e, _ in data}):
        have = {m: data[(env, m)] for m in METHODS if (env, m) in data}
        if "ours" not in have:
            continue
        ratio = {m: _stat(r, "goals_to_collisions") for m, r in have.items()}
        cols = {m: _stat(r, "collisions") for m, r in have.items()}
        goals = {m: _stat(r, "goals") for m, r in have.items()}
        others = [m for m in have if m not in ("ours", "ours_goal")]
        if others:
            out.append((env, "ours has the highest goals-to-collisions ratio", max(ratio, key=ratio.get) == "ours",
                        ", ".join(f"{m} {ratio[m]:.2f}" for m in have),
                        _spread_of_best(have, "goals_to_collisions", ratio, "ours")))
        for m in ("sac", "sac_lag", "sac_pid"):
            if m in have:
                out.append((env, f"ours collides less than {m}", cols["ours"] < cols[m],
                            f"ours {cols['ours']:.1f} vs {m} {cols[m]:.1f}", _spread(have, "collisions", "ours", m)))
        if "mpc_tuned" in have:
            out.append((env, "ours reaches more goals than mpc_tuned", goals["ours"] > goals["mpc_tuned"],
                        f"ours {goals['ours']:.1f} vs mpc_tuned {goals['mpc_tuned']:.1f}",
                        _spread(have, "goals", "ours", "mpc_tuned")))
            per_10k = cols["mpc_tuned"] / max(_stat(have["mpc_tuned"], "step") / 1e4, 1e-9)
            out.append((env, "mpc_tuned has near-zero collisions (at most 1 per 10,000 steps)", per_10k <= 1.0,
                        f"mpc_tuned {cols['mpc_tuned']:.1f} in {_stat(have['mpc_tuned'], 'step'):,.0f} steps",
                        "one seed" if len(have["mpc_tuned"]) < 2 else "mean over its seeds"))
        if "sac" in have:
            out.append((env, "sac reaches the most goals", max(goals, key=goals.get) == "sac",
                        ", ".join(f"{m} {goals[m]:.1f}" for m in have), _spread_of_best(have, "goals", goals, "sac")))
        if "ours_goal" in have:
            out.append((env, "the goal-informed supervisor (ablation) collides more", cols["ours_goal"] > cols["ours"],
                        f"ours_goal {cols['ours_goal']:.1f} vs ours {cols['ours']:.1f}",
                        _spread(have, "collisions", "ours_goal", "ours")))
    return out


SHIELD_METHODS = ("ours", "ours_goal", "mpc_tuned")
GEN1_RUNS = "results/runs_gen1"
"""Where the comparison runs of the shield methods made with the first shield generation are kept."""


def shield_generation(config: dict) -> int:
    """The shield generation a resolved config (a run's or an evaluation's "config") describes: 2 has
    the barrier without a plateau and the weight floor (shield.w_min, docs/shield.md), 1 does not."""
    return 2 if "w_min" in (config.get("shield") or {}) else 1


def run_generations(runs: str) -> dict[tuple[str, str], dict[int, list[tuple[str, str]]]]:
    """{(env, shield method): {generation: [(seed, code version), ...]}} of the runs under `runs`."""
    from .plot import iter_runs  # noqa: PLC0415

    out: dict[tuple[str, str], dict[int, list[tuple[str, str]]]] = {}
    for env, method, seed, path in iter_runs(runs):
        if method not in SHIELD_METHODS:
            continue
        cfg_path = os.path.join(os.path.dirname(path), "config.json")
        with open(cfg_path, encoding="utf-8") as f:
            info = json.load(f)
        gen = shield_generation(info.get("config", {}))
        out.setdefault((env, method), {}).setdefault(gen, []).append((seed, str(info.get("code_version", "?"))))
    return out


def check_generations(runs: str) -> dict[tuple[str, str], dict[int, list[tuple[str, str]]]]:
    """run_generations, refusing (ValueError naming them) a method whose seeds in one environment
    were made with different shield generations: their mean would mix two shields."""
    gens = run_generations(runs)
    for (env, method), by_gen in sorted(gens.items()):
        if len(by_gen) > 1:
            seeds = "; ".join(f"generation {g}: seeds {', '.join(s for s, _ in v)}" for g, v in sorted(by_gen.items()))
            raise ValueError(f"{runs}/{env}/{method} mixes shield generations ({seeds}); keep one generation "
                             f"there and move the others' runs to {GEN1_RUNS}")
    return gens


def generation_lines(gens: dict) -> list[str]:
    """Table rows: each shield method's generation per environment, with the code versions."""
    rows = []
    for (env, method), by_gen in sorted(gens.items()):
        for g, seeds in sorted(by_gen.items()):
            versions = ", ".join(sorted({v for _, v in seeds}))
            rows.append(f"| {env} | {method} | {g} | {', '.join(s for s, _ in sorted(seeds))} | {versions} |")
    return rows


def coverage(runs: str) -> list[str]:
    """Per environment: how many of the planned runs are committed, and which are still missing."""
    from .plot import iter_runs  # noqa: PLC0415

    have = {(e, m, s) for e, m, s, _ in iter_runs(runs)}
    lines = []
    for env in ENVIRONMENTS:
        by_seeds: dict[tuple[str, ...], list[str]] = {}  # the seeds still missing -> methods
        for m in METHODS:
            seeds = tuple(s for s in PLANNED_SEEDS if (env, m, s) not in have)
            if seeds:
                by_seeds.setdefault(seeds, []).append(m)
        n = len(METHODS) * len(PLANNED_SEEDS) - sum(len(s) * len(ms) for s, ms in by_seeds.items())
        gaps = "; ".join(("seed" if len(s) == 1 else "seeds") + f" {', '.join(s)} of " +
                         ("every method" if len(ms) == len(METHODS) else ", ".join(ms))
                         for s, ms in by_seeds.items()) or "none"
        lines.append(f"| {env} | {n} of {len(METHODS) * len(PLANNED_SEEDS)} | {gaps} |")
    return lines


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


RUN_ONLY_KEYS = ("checkpoint_every", "checkpoint_every_s", "metrics_every", "torch_threads", "device")
"""Config keys that say how a run was kept, not what it trained: left out of a variant's changes."""


def _variant_runs(runs: str, variants_dir: str):
    """(env, name, seed, its config.json, its metrics, comparison run folder or None) of each run
    under <variants_dir>/<env>/<name>/<seed>; the comparison run is <runs>/<env>/<method>/<seed>."""
    from .plot import iter_runs, read_metrics  # noqa: PLC0415

    for env, name, seed, path in iter_runs(variants_dir):
        with open(os.path.join(os.path.dirname(path), "config.json"), encoding="utf-8") as f:
            var_cfg = json.load(f)
        base_dir = os.path.join(runs, env, var_cfg["method"], seed)
        yield (env, name, seed, var_cfg, read_metrics(path),
               base_dir if os.path.exists(os.path.join(base_dir, "metrics.csv")) else None)


def _at_step(m: dict, step: int) -> dict:
    return {k: v[m["step"] == step][0] for k, v in m.items()}


def _steps(m: dict) -> set:
    return set(m["step"].astype(int)) if len(m) else set()


def variants(runs: str, variants_dir: str) -> list[str]:
    """Table rows: each run under <variants_dir>/<env>/<name>/<seed> beside the comparison run of
    its method, env and seed, both at the last step both reached, with the settings that differ."""
    from .plot import read_metrics  # noqa: PLC0415

    rows = []
    for env, name, seed, var_cfg, var_m, base_dir in _variant_runs(runs, variants_dir):
        if base_dir is None:
            continue
        with open(os.path.join(base_dir, "config.json"), encoding="utf-8") as f:
            base_cfg = json.load(f)
        a, b = _flat(base_cfg["config"]), _flat(var_cfg["config"])
        diff = ", ".join(f"{k.removeprefix('extra.')} {a.get(k)} → {b.get(k)}" for k in sorted(set(a) | set(b))
                         if a.get(k) != b.get(k) and k.rsplit(".", 1)[-1] not in RUN_ONLY_KEYS) or "none"
        tables = {"default": read_metrics(os.path.join(base_dir, "metrics.csv")), name: var_m}
        step = max(_steps(tables["default"]) & _steps(var_m), default=None)
        if step is None:
            continue
        for label, m in tables.items():
            r = _at_step(m, step)
            rows.append(f"| {env} | {var_cfg['method']} | {seed} | {label} | {step} | {int(r['goals'])} | "
                        f"{int(r['collisions'])} | {int(r['stuck'])} | {int(r['episodes'])} | "
                        f"{r['goals_to_collisions']:.2f} | {diff if label == name else ''} |")
    return rows


PILOT_STEPS = (10_000, 20_000, 30_000)


def pilot_rows(runs: str, variants_dir: str, steps=PILOT_STEPS) -> list[str]:
    """Table rows: every variant run and the comparison run of its method, env and seed, at each
    of `steps` both reached: accumulated goals, collisions, stuck, and the agents' entropy
    temperatures α and mean log π there (nan where a run did not log them)."""
    from .plot import read_metrics  # noqa: PLC0415

    def row(env, method, seed, label, m, step):
        r = _at_step(m, step)
        f = lambda k: f"{r[k]:.3g}" if k in r and np.isfinite(r[k]) else "–"  # noqa: E731
        return (f"| {env} | {method} | {seed} | {label} | {step} | {int(r['goals'])} | {int(r['collisions'])} | "
                f"{int(r['stuck'])} | {int(r['episodes'])} | {f('supervisor_alpha')} | {f('supervisor_log_pi')} | "
                f"{f('task_alpha')} |")

    out, done = [], set()
    for env, name, seed, var_cfg, m, base_dir in _variant_runs(runs, variants_dir):
        method = var_cfg["method"]
        base = read_metrics(os.path.join(base_dir, "metrics.csv")) if base_dir else {}
        for step in steps:
            if step not in _steps(m):
                continue
            if (env, method, seed, step) not in done and step in _steps(base):
                out.append(row(env, method, seed, "comparison", base, step))
                done.add((env, method, seed, step))
            out.append(row(env, method, seed, name, m, step))
    return out


def _run_time(runs: str) -> list[str]:
    lines = []
    for (env, method), rows in sorted(final_rows(runs, common_step=False).items()):
        for row in rows:
            lines.append(f"| {env}/{method}/{row['seed']} | {int(float(row['step']))} | "
                         f"{float(row['wall_s']) / 3600:.2f} h |")
    return lines


def build(runs: str, results: str, out_dir: str = "docs", gen1_runs: str = GEN1_RUNS) -> str:
    gens = check_generations(runs)
    data = final_rows(runs)
    compared = {env: "no common step" if n is None else f"{n:,}" for env, n in sorted(common_steps(runs).items())}
    parts = ["# Results", "",
             f"Generated by `dynshield report --runs {runs} --results {results}` from the runs' `metrics.csv` and "
             "`config.json`; do not edit by hand.", "",
             "Methods are compared after the same number of env steps: the last step that every run of the "
             "environment reached (" + (", ".join(f"{e}: {n}" for e, n in compared.items()) or "no runs") +
             f"; the paper: {PAPER_STEPS:,}). Each run's own length and wall time are in the last table.",
             "", "## Sweep coverage", "",
             f"The comparison is {len(METHODS)} methods × seeds {', '.join(PLANNED_SEEDS)} in every environment. "
             "Runs not listed as committed here have not been run yet; nothing stands in for them.", "",
             "| env | runs committed | still missing |", "|---|---|---|", *coverage(runs),
             "", "## Final accumulated goals, collisions and their ratio (mean ± std over seeds)", "",
             "The std is the sample standard deviation over seeds; a method with one seed so far is shown "
             "without one (one seed has no spread to show). `sac`, `sac_lag` and `sac_pid` use no shield.", "",
             summary_markdown(runs)]
    if gens:
        parts += ["", "### Shield generation of each run", "",
                  "Generation 2: the dynamic shield's barrier without a plateau, the weight floor w_min and the "
                  "contact check (docs/shield.md); generation 1: before them. A method's mean above is over "
                  "runs of one generation only (the page refuses a mix).", "",
                  "| env | method | shield generation | seeds | code version |", "|---|---|---|---|---|",
                  *generation_lines(gens)]
    gen1 = os.path.isdir(gen1_runs) and final_rows(gen1_runs)
    if gen1:
        parts += ["", "## First shield generation (superseded)", "",
                  f"The comparison runs of the shield methods made with the first generation (`{gen1_runs}`), "
                  "for comparison; not part of the table above or the claims.", "",
                  summary_markdown(gen1_runs)]
        for name, title in (("figure_gen1.png", "First generation: training curves"),
                            ("ablation_gen1.png", "First generation: ablation")):
            if os.path.exists(os.path.join(results, name)):
                rel = os.path.relpath(os.path.abspath(os.path.join(results, name)), os.path.abspath(out_dir))
                parts += ["", f"![{title}]({rel})"]
        parts.append("")
    for name, title in (("figure.png", "Training curves (paper layout)"), ("ablation.png", "Ablation: goal information for the supervisor")):
        if os.path.exists(os.path.join(results, name)):
            parts += [f"## {title}", "", f"![{title}]({os.path.relpath(os.path.abspath(os.path.join(results, name)), os.path.abspath(out_dir))})", ""]
    evals = sorted(glob(os.path.join(results, "eval", "*.json")))
    if evals:
        parts += ["## Evaluation of the shipped policies", "",
                  "`dynshield evaluate` on new episode seeds; policy: the folder evaluated ('(replaced since)': it now holds "
                  "a policy trained for other steps, the row is kept for comparison); actions: the policies' mean (deterministic) or "
                  "sampled; shield: 'dynamic (default weights)' is the dynamic shield with the fixed shield.default_weights "
                  "in place of the supervisor; shield gen.: the shield generation the evaluation ran with (its code's, "
                  "whatever the policy was trained with); settings: `--set` overrides of the trained config; ± is the standard error of the "
                  "mean over episodes; turn reversals: steps per 1,000 whose applied ω reverses a strong turn of the step "
                  "before, and the same of the task agent's own ω (a_RL); R0 jumps: steps per 1,000 at which the "
                  "supervisor's r_v or r_ω changes by more than a factor of 10; interventions: steps per 1,000 at which the "
                  "applied (v, ω) differs from the task agent's by more than 10% of the range of v or of ω; "
                  "collision kinds: what the tick before each collision knew of the contact (fallback: the shield "
                  "had fallen back; sector point: the robot ended on one of the points the shield keeps clear of; "
                  "lidar return: on a return the sectors' nearest points did not carry; unseen: on none; blank "
                  "where the evaluation predates the count); "
                  "supervisor at bounds: % of the learned supervisor's action components within 0.01 of ±1 "
                  "(the ends of its squashed range; blank where no evaluation measured it).", "",
                  "| policy | trained steps | shield | shield gen. | settings | actions | episodes | goals/ep | collisions/ep "
                  "| collision kinds | success | stuck "
                  "| fallbacks | mean speed | turn reversals | task turn reversals | R0 jumps | interventions "
                  "| supervisor at bounds |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for path in evals:
            e = read_evaluation(path)
            sem = e.get("goals_per_episode_sem")
            goals = f"{e['goals_per_episode']:.2f}" + (f" ± {sem:.2f}" if sem is not None and np.isfinite(sem) else "")
            shield = e["shield"] + (" (default weights)" if e.get("supervisor") == "default weights" else "")
            gen = shield_generation(e.get("config", {})) if e["shield"] != "passthrough" else "—"
            parts.append(f"| {policy_label(e)} | {e.get('trained_steps', '')} | {shield} | {gen} | "
                         f"{' '.join(e.get('overrides') or []) or 'as trained'} | {e.get('actions', 'mean')} | "
                         f"{e['episodes']} | {goals} | {e['collisions_per_episode']:.2f} | {_kinds(e)} | {e['success_rate']:.2f} | "
                         f"{e['stuck_rate']:.2f} | {e['shield_fallbacks']} | {e['mean_speed_mps']:.2f} | "
                         + " | ".join(_per_1000(e.get(k)) for k in ("turn_reversal_rate", "task_turn_reversal_rate",
                                                                    "r0_jump_rate", "intervention_rate"))
                         + f" | {_percent(e.get('supervisor_bound_rate'))} |")
        parts.append("")
    base = gen1_runs if gen1 else runs  # the settings experiments were made beside the first generation's runs
    var = variants(base, os.path.join(results, "variants"))
    if var:
        parts += ["## Setting experiments", "",
                  "Training runs with one setting changed (under `results/variants/<env>/<name>/<seed>`), each "
                  "beside the comparison run of the same method, environment and seed, at the last step both "
                  "reached. Accumulated counts; the last column is what the variant changed.", "",
                  "| env | method | seed | run | step | goals | collisions | stuck | episodes | goals / collisions "
                  "| changed |", "|---|---|---|---|---|---|---|---|---|---|---|", *var, ""]
    pil = pilot_rows(base, os.path.join(results, "variants"))
    if pil:
        parts += ["## Setting experiments over training", "",
                  "The same runs at 10,000, 20,000 and 30,000 steps (the comparison run first at each step): "
                  "accumulated counts, and the supervisor's and the task agent's entropy temperature α and the "
                  "supervisor's mean log π of the last update there (the soft reward of a step is r − α·log π). "
                  "The `gen2*` runs are the pilots of the second shield generation (docs/shield.md).", "",
                  "| env | method | seed | run | step | goals | collisions | stuck | episodes | supervisor α "
                  "| supervisor log π | task α |", "|---|---|---|---|---|---|---|---|---|---|---|---|", *pil, ""]
    cl = claims(data)
    if cl:
        parts += ["## The paper's claims, checked against these runs", "",
                  "Means over the seeds so far; seeds: whether the difference that decides the claim is larger "
                  "than the two methods' seed-to-seed spread (the sum of their standard deviations), which "
                  "needs at least two seeds of each.", "",
                  "| env | claim | here | numbers | seeds |", "|---|---|---|---|---|"]
        parts += [f"| {e} | {c} | {'agrees' if ok else 'differs'} | {n} | {sp} |" for e, c, ok, n, sp in cl]
        parts.append("")
    parts += ["## Runs and their wall time", "", "| run | steps | wall time |", "|---|---|---|", *_run_time(runs), ""]
    if gen1:
        parts += [f"First generation (`{gen1_runs}`):", "", "| run | steps | wall time |", "|---|---|---|",
                  *_run_time(gen1_runs), ""]
    return "\n".join(parts)


def draw_figures(runs: str, results: str, suffix: str = "") -> None:
    """<results>/figure<suffix>.png from `runs`, and ablation<suffix>.png where `runs` has ours_goal
    runs (else a stale one is removed: the page links what exists)."""
    from .plot import collect, plot_ablation, plot_main  # noqa: PLC0415

    data = collect(runs)
    if not data:
        return
    plot_main(data, os.path.join(results, f"figure{suffix}.png"))
    ablation = os.path.join(results, f"ablation{suffix}.png")
    if any(m == "ours_goal" for _, m in data):
        plot_ablation(data, ablation)
    elif os.path.exists(ablation):
        os.remove(ablation)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dynshield report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", default="results/runs")
    p.add_argument("--results", default="results")
    p.add_argument("--out", default="docs/results.md")
    p.add_argument("--discussion", default="docs/results_discussion.md",
                   help="hand-written discussion appended verbatim (no numbers in it)")
    p.add_argument("--gen1-runs", default=GEN1_RUNS,
                   help="the shield methods' first-generation runs, shown apart (default results/runs_gen1)")
    p.add_argument("--no-figures", action="store_true",
                   help="keep <results>/figure.png and ablation.png (default: redraw them from --runs)")
    args = p.parse_args(argv)
    if not args.no_figures:
        draw_figures(args.runs, args.results)
        if os.path.isdir(args.gen1_runs):
            draw_figures(args.gen1_runs, args.results, suffix="_gen1")
    try:
        text = build(args.runs, args.results, os.path.dirname(os.path.abspath(args.out)), args.gen1_runs)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if os.path.exists(args.discussion):
        with open(args.discussion, encoding="utf-8") as f:
            text += "\n" + f.read()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w", encoding="utf-8") as f:
        f.write(text)
    print(json_line({"report": args.out, "claims": len(claims(final_rows(args.runs)))}))
    return 0
