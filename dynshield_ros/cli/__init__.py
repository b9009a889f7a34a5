"""`dynshield`: the user CLI (demo, train, replay, plot, bench, ...).

Each subcommand lives in its own module and is imported only when used, so `dynshield --help`
stays fast and a missing optional dependency only affects its own command.
"""
from __future__ import annotations

import argparse
import importlib
import json
import math
import sys

# subcommand -> (module, help). Each module has main(argv: list[str]) -> int.
COMMANDS = {
    "bringup": ("dynshield_ros.cli.bringup", "start the control loop's nodes with a robot profile (--sim: rehearse it)"),
    "demo": ("dynshield_ros.cli.demo", "run the simulated ROSbot with the shielded policies"),
    "train": ("dynshield_ros.cli.train", "train one method on one environment"),
    "experiment": ("dynshield_ros.cli.experiment", "run a sweep of training runs"),
    "evaluate": ("dynshield_ros.cli.evaluate", "evaluate a policy deterministically"),
    "replay": ("dynshield_ros.cli.replay", "replay / inspect / re-shield an MCAP recording"),
    "plot": ("dynshield_ros.cli.plot", "plot training metrics like the paper's figure"),
    "preflight": ("dynshield_ros.cli.preflight", "check topics and policy files before the robot moves"),
    "report": ("dynshield_ros.cli.report", "generate docs/results.md from the committed runs"),
    "params": ("dynshield_ros.cli.params", "the nodes' parameter reference (docs/parameters.md)"),
    "ship": ("dynshield_ros.cli.ship", "put a finished run's policy in policies/ and evaluate it"),
    "manifest": ("dynshield_ros.cli.manifest", "write or check a policy folder's manifest.json (SHA-256 of its files)"),
}
BENCHES = ("sim", "shield", "sac", "pendulum", "train", "loop")


def positive_int(text: str) -> int:
    """argparse type: a whole number >= 1, else a usage error naming the value."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: expected 1 or more")
    return value


def progress_bar(total: int | None, desc: str, unit: str = "it", initial: int = 0, disable: bool = False,
                 iterable=None, mininterval_s: float = 0.1):
    """A tqdm bar on stderr, so that stdout keeps a command's output and its last JSON line; over
    `iterable` if given (it then closes itself at the end), redrawn at most every `mininterval_s`.

    `initial` counts as done but not towards the rate, so a resumed bar's ETA is that of this run."""
    from tqdm import tqdm  # noqa: PLC0415

    return tqdm(iterable, total=total, desc=desc, unit=unit, initial=initial, file=sys.stderr,
                dynamic_ncols=True, disable=disable, mininterval=mininterval_s)


def _strict(obj):
    """`obj` with every non-finite float (NaN, ±inf) as None, which strict JSON readers accept."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict(v) for v in obj]
    return obj


def json_line(obj, **kwargs) -> str:
    """The one JSON object a command prints last: strict JSON (NaN and ±inf become null)."""
    return json.dumps(_strict(obj), allow_nan=False, **kwargs)


def kinds_text(counts: dict[str, int]) -> str:
    """Counts by kind as one phrase: {"lidar return": 10, "fallback": 1} → "lidar return 10, fallback 1"."""
    return ", ".join(f"{kind} {n}" for kind, n in counts.items())


def finite_float(text: str) -> float:
    """argparse type: a finite number, else a usage error naming the value."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number")
    return value


def parse_sets(items: list[str], sections: tuple[str, ...] | None = None) -> dict:
    """`--set` items → overrides, values read as YAML.

    Without `sections`: ['start_steps=500'] → {'start_steps': 500}. With `sections`:
    ['shield.n_starts=2'] → {'shield': {'n_starts': 2}}, SECTION one of `sections`.
    A malformed item raises ValueError naming it and the expected form.
    """
    import yaml  # noqa: PLC0415

    out: dict = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if sections is None:
            if not sep or not key:
                raise ValueError(f"--set {item!r}: expected KEY=VALUE")
            out[key] = yaml.safe_load(value)
            continue
        section, dot, name = key.partition(".")
        if not sep or not dot or section not in sections or not name:
            raise ValueError(f"--set {item!r}: expected SECTION.KEY=VALUE with SECTION one of {list(sections)}")
        out.setdefault(section, {})[name] = yaml.safe_load(value)
    return out


def _bench(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="dynshield bench", description="benchmarks; last line is one JSON object")
    p.add_argument("name", choices=BENCHES)
    if argv and argv[0] in ("-h", "--help"):
        p.print_help()
        return 0
    # only the name is ours (none: argparse's usage error, exit code 2); the rest, --help included,
    # belongs to the benchmark
    args = p.parse_args(argv[:1])
    return int(importlib.import_module(f"dynshield_ros.cli.bench.{args.name}").main(argv[1:]) or 0)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="dynshield", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", metavar="COMMAND")
    for name, (_mod, text) in COMMANDS.items():
        sub.add_parser(name, help=text, add_help=False)
    sub.add_parser("bench", help=f"benchmarks: {', '.join(BENCHES)}", add_help=False)
    if not argv or argv[0] in ("-h", "--help"):
        p.print_help()
        return 0
    cmd, rest = argv[0], argv[1:]
    if cmd == "bench":
        return _bench(rest)
    if cmd not in COMMANDS:
        p.error(f"unknown command {cmd!r}; expected one of {sorted([*COMMANDS, 'bench'])}")
    return int(importlib.import_module(COMMANDS[cmd][0]).main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
