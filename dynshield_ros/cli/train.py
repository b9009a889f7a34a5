"""`dynshield train`: train one method on one environment, with checkpoints, resume and recording.

    dynshield train --method ours --env env1 --seed 0 --steps 200000 --out runs/env1/ours/0
    dynshield train ... --resume          # continue a killed run from its last checkpoint
    dynshield train ... --record          # also write MCAP episodes to <out>/recordings

A run checkpoints at its start, every train.checkpoint_every steps, after train.checkpoint_every_s
of wall time and when Ctrl-C (SIGINT) or SIGTERM stops it (after the step in progress; a second
signal stops it at once): an interrupted run resumes with --resume.
"""
from __future__ import annotations

import argparse
import contextlib
import signal
import sys

from ..core.config import ENVIRONMENTS
from ..core.pipeline import METHODS
from . import json_line, parse_sets, positive_int, progress_bar


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dynshield train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--method", required=True, help=f"one of {', '.join(METHODS)}")
    p.add_argument("--env", required=True, help=f"one of {', '.join(ENVIRONMENTS)}")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=positive_int, default=None, help="total env steps (default: config)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--resume", action="store_true", help="continue from <out>/checkpoint.pt")
    p.add_argument("--config", action="append", default=None, help="YAML config file(s) instead of config/*.yaml")
    p.add_argument("--device", default=None, help="auto, cpu or cuda: where the networks and buffers live "
                                                   "(default: train.device, cpu)")
    p.add_argument("--record", action="store_true", help="record MCAP episodes to <out>/recordings")
    p.add_argument("--record-every", type=positive_int, default=50,
                   help="with --record: the first episode and every k-th after it (plus every collision; default 50)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a train.* value, e.g. --set start_steps=500")
    p.add_argument("--no-progress", action="store_true")
    return p


def validate_names(parser: argparse.ArgumentParser, method: str, env: str) -> None:
    if method not in METHODS:
        parser.error(f"unknown method {method!r}; valid methods: {', '.join(METHODS)}")
    if env not in ENVIRONMENTS:
        parser.error(f"unknown environment {env!r}; valid environments: {', '.join(ENVIRONMENTS)}")


class TrainingProgress:
    """The training bar, in two phases with a rate and an ETA each: the warm-up (the steps before
    `learning_from`, train.update_after: random actions, no gradient steps), then learning up to
    `total` steps. A learning step costs many warm-up steps, so one rate over both would promise an
    end far too early. `step`: where the run starts (a resumed run's checkpoint)."""

    def __init__(self, total: int, learning_from: int, step: int = 0, disable: bool = False):
        self.total, self.learning_from, self.disable = total, min(learning_from, total), disable
        self.bar = None
        self._open(step)

    def _open(self, step: int) -> None:
        if step < self.learning_from:
            self.bar = progress_bar(self.learning_from, "warm-up (no learning)", "step", step, self.disable)
        else:
            self.bar = progress_bar(self.total, "learning", "step", step, self.disable)

    def step(self, step: int) -> None:
        """After env step `step`."""
        self.bar.update(step - self.bar.n)
        if step == self.learning_from and step < self.total:
            self.bar.close()
            self._open(step)

    def metrics(self, row: dict) -> None:
        self.bar.set_postfix(goals=row["goals"], collisions=row["collisions"],
                             ratio=f"{row['goals_to_collisions']:.2f}")

    def close(self) -> None:
        self.bar.close()


@contextlib.contextmanager
def stop_on_signals(trainer):
    """While inside: SIGINT and SIGTERM ask `trainer` to stop after its current env step (it then
    checkpoints) instead of killing it mid-step; the signal after that acts as it did before. A
    handler installed outside Python (rclpy's, in a process that initialised ROS) is left alone."""
    previous = {}

    def handler(signum, _frame):
        trainer.request_stop(signal.Signals(signum).name)
        for sig, old in previous.items():
            signal.signal(sig, old)

    for sig in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(sig) is not None:
            previous[sig] = signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    validate_names(parser, args.method, args.env)
    try:
        overrides = parse_sets(args.set)
    except ValueError as e:
        parser.error(str(e))
    if args.device:
        overrides["device"] = args.device
    from ..core.train import make_trainer  # noqa: PLC0415 (torch import only when training)

    sink = trainer = bar = None
    started = False
    try:
        try:  # bad settings, config files or run folders are usage errors, before any training
            if args.record:
                from ..ros.train_record import TrainingRecorder  # noqa: PLC0415

                sink = TrainingRecorder(f"{args.out}/recordings", every_k=args.record_every)
            trainer = make_trainer(args.method, args.env, args.seed, args.steps, args.out, args.config, sink,
                                   **overrides)
            if sink is not None:
                sink.set_run_metadata(trainer.run_info())
            trainer.start(resume=args.resume)
            if sink is not None:
                print(sink.plan(), file=sys.stderr)
        except (ValueError, OSError) as exc:  # FileExistsError (an occupied run folder) is an OSError
            print(f"error: {exc}", file=sys.stderr)
            return 2
        started = True
        t = trainer.tcfg
        bar = TrainingProgress(t.total_steps, t.update_after, trainer.step, disable=args.no_progress)
        with stop_on_signals(trainer):
            row = trainer.train_to(progress=bar.metrics, on_step=bar.step)
        if trainer.stop_requested is not None:
            bar.close()  # before the message, which the bar would otherwise overwrite
            print(f"\n{trainer.stop_requested}: stopped at step {trainer.step} and checkpointed; "
                  "resume with --resume", file=sys.stderr)
            return 128 + signal.Signals[trainer.stop_requested].value
    except KeyboardInterrupt:  # before training started, or a second Ctrl-C
        print("\ninterrupted: resume with --resume (continues from the last checkpoint)" if started
              else "\ninterrupted before training started", file=sys.stderr)
        return 130
    finally:  # one place closes whatever was opened
        if bar is not None:
            bar.close()
        if sink is not None:
            sink.close()
        if trainer is not None:
            trainer.close()
    print(json_line({"method": args.method, "env": args.env, "seed": args.seed, **row}))
    return 0
