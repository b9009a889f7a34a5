"""`dynshield replay`: play an MCAP recording on its ROS topics, inspect it, or re-shield it.

    dynshield replay FILE [--rate 2] [--loop] [--topics /scan /cmd_vel] [--start-offset 3.5]
    dynshield replay --info FILE [--json]
    dynshield replay --reshield FILE --mode tuned|dynamic [--config YAML ...]

Playback is like `ros2 bag play --clock`: each message is published at its recorded (sim) time
scaled by 1/rate, on a publisher with the recorded QoS (SensorDataQoS for /scan), and /clock
carries the recorded time so nodes with use_sim_time follow it. A damaged file is reported and
what could be read of it is played.

--reshield runs the shield offline on the recorded inputs: for each recorded /cmd_vel it takes the
latest /scan (through the scan adapter), /task/cmd_vel and /shield/weights at or before that time,
solves, and reports how its action differs from the recorded one (last line: one JSON object).
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..ros import convert
from ..ros.recording import (
    RawMessage,
    RecordingError,
    RecordingInfo,
    qos_from_yaml,
    read_info,
    read_messages,
)
from ..ros.replay import PlayStats, RecordingPlayer
from . import finite_float, json_line

DIFF_TOL = 1e-3
"""An action component differing by more than this counts as a different action."""


# ---------------------------------------------------------------------------------------------
# --info
# ---------------------------------------------------------------------------------------------

def _qos_words(qos_yaml: str) -> str:
    q = qos_from_yaml(qos_yaml)
    return f"{q.reliability.short_key}, {q.durability.short_key}, depth {q.depth}"


def format_info(info: RecordingInfo) -> str:
    lines = [f"file:      {info.path}",
             f"status:    {'complete' if info.complete else 'DAMAGED: ' + str(info.problem)}",
             f"duration:  {info.duration_s:.3f} s (sim time {info.start_ns * 1e-9:.3f} .. {info.end_ns * 1e-9:.3f} s)",
             f"messages:  {info.message_count}", "topics:"]
    width = max((len(t) for t in info.topics), default=0)
    for name, t in sorted(info.topics.items()):
        lines.append(f"  {name:<{width}}  {t.count:>6}  {t.type}  [{_qos_words(t.offered_qos_profiles)}]")
    run = {k: v for k, v in info.run.items() if k != "config"}
    lines.append("run:       " + (", ".join(f"{k}={v}" for k, v in run.items()) or "(no dynshield metadata)"))
    if "config" in info.run:
        cfg = info.run["config"]
        lines.append("config:    " + (", ".join(sorted(cfg)) if isinstance(cfg, dict) else str(cfg)[:200])
                     + "  (--json prints it)")
    only_in_record = record_only_events(info)
    if info.episode:
        ep = {k: v for k, v in info.episode.items() if k != "events"}
        lines.append("episode:   " + ", ".join(f"{k}={v}" for k, v in ep.items()))
    else:
        lines.append("episode:   (not ended: no dynshield.episode record)")
    lines.append(f"events:    {len(info.events)} on /episode/events"
                 + (f", {len(only_in_record)} more in the episode record only" if only_in_record else ""))
    for ev in shown_events(info.events):
        rest = {k: v for k, v in ev.items() if k != "t_ns"}
        lines.append(f"  t={ev['t_ns'] * 1e-9:9.3f} s  {json.dumps(rest, sort_keys=True)}")
    for ev in only_in_record:
        lines.append(f"  (episode record)  {json.dumps(ev, sort_keys=True, default=str)}")
    return "\n".join(lines)


def shown_events(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The /episode/events of a recording as --info shows them: a `goal_reached` names the goal
    reached (`goal`) and the next one (`next_goal`). Recordings made before `next_goal` existed
    held the next goal in `goal`; there the reached one is the goal the episode had before (of its
    `reset`, or of the goal_reached before), and the next one is moved to `next_goal`."""
    out, current = [], None
    for ev in events:
        ev = dict(ev)
        if ev.get("event") == "goal_reached" and "next_goal" not in ev and "goal" in ev:
            ev["next_goal"] = ev.pop("goal")
            if current is not None:
                ev["goal"] = current
        if ev.get("event") == "reset":
            current = ev.get("goal")
        elif ev.get("event") == "goal_reached":
            current = ev.get("next_goal")
        out.append(ev)
    return out


def _event_key(ev: Any) -> tuple:
    """(kind, step) of an event: /episode/events messages name it `event`, the training recorder's
    episode record `type`."""
    if not isinstance(ev, dict):
        return (str(ev), None)
    return (ev.get("event", ev.get("type")), ev.get("step"))


def record_only_events(info: RecordingInfo) -> list:
    """The events of the `dynshield.episode` record that no /episode/events message of the
    recording is (both list an episode's events; each is printed once)."""
    recorded = info.episode.get("events") or [] if info.episode else []
    recorded = recorded if isinstance(recorded, list) else [recorded]
    seen: dict[tuple, int] = {}
    for ev in info.events:
        seen[_event_key(ev)] = seen.get(_event_key(ev), 0) + 1
    out = []
    for ev in recorded:
        k = _event_key(ev)
        if seen.get(k, 0) > 0:
            seen[k] -= 1
        else:
            out.append(ev)
    return out


def info_dict(info: RecordingInfo) -> dict[str, Any]:
    return {"path": info.path, "complete": info.complete, "problem": info.problem,
            "duration_s": info.duration_s, "start_ns": info.start_ns, "end_ns": info.end_ns,
            "message_count": info.message_count,
            "topics": {n: {"type": t.type, "count": t.count} for n, t in sorted(info.topics.items())},
            "run": info.run, "episode": info.episode, "events": shown_events(info.events)}


# ---------------------------------------------------------------------------------------------
# --reshield
# ---------------------------------------------------------------------------------------------

INPUT_TOPICS = {"scan": "/scan", "task": "/task/cmd_vel", "weights": "/shield/weights", "cmd": "/cmd_vel"}


def recorded_config(info: RecordingInfo, config_files: Sequence[str] = ()):
    """The Config a recording was made with (the `config` of its `dynshield` metadata), else the
    defaults for its environment; `config_files` are overlaid on it."""
    from ..core import config as core_config  # noqa: PLC0415

    cfg = None
    recorded = info.run.get("config")
    if isinstance(recorded, dict):
        try:
            cfg = core_config.from_dict(core_config.typed_sections(recorded), core_config.Config())
        except ValueError as exc:
            print(f"warning: the recorded config does not load ({exc}); using the defaults", file=sys.stderr)
    if cfg is None:
        env = info.run.get("env")
        env = env if env in core_config.ENVIRONMENTS else None
        if not isinstance(recorded, dict):
            print(f"warning: {info.path} holds no run config (its dynshield metadata is missing or damaged); "
                  f"using the defaults of {env or 'the default environment'}", file=sys.stderr)
        cfg = core_config.default_config(env)
    for path in config_files:
        cfg = core_config.overlay_file(path, cfg)
    return cfg


def reshield(path: str, mode: str, cfg=None, on_problem: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Re-run the `tuned` or `dynamic` shield on a recording's inputs; statistics of the
    difference to the recorded /cmd_vel (see module docstring)."""
    if mode not in ("tuned", "dynamic"):
        raise ValueError(f"mode={mode!r}: expected 'tuned' or 'dynamic'")
    cls_name = "DynamicShield" if mode == "dynamic" else "TunedShield"
    try:
        shield_cls = getattr(importlib.import_module("dynshield_ros.core.shield"), cls_name)
    except (ImportError, AttributeError) as exc:
        raise RecordingError(f"--reshield --mode {mode} needs dynshield_ros.core.shield.{cls_name}: {exc}") from None
    info = read_info(path)
    cfg = cfg if cfg is not None else recorded_config(info)
    shield = shield_cls(cfg)
    default_w = np.asarray(cfg.shield.default_weights, dtype=np.float64)

    # inputs of a tick are used by that tick's /cmd_vel even if recorded after it
    order = {INPUT_TOPICS["cmd"]: 1}
    msgs = sorted(read_messages(path, topics=list(INPUT_TOPICS.values()), on_problem=on_problem),
                  key=lambda x: (x[2], order.get(x[0], 0)))
    obstacles = a_rl = weights = None
    recorded, shielded, solve_s = [], [], []
    skipped, default_weight_steps = 0, 0
    for topic, msg, _t in msgs:
        if topic == INPUT_TOPICS["scan"]:
            _scan01, obstacles = convert.scan_msg_to_arrays(msg, cfg)
        elif topic == INPUT_TOPICS["task"]:
            a_rl = convert.twist_to_vel(msg)
        elif topic == INPUT_TOPICS["weights"]:
            weights = np.asarray(msg.data, dtype=np.float64)
        elif obstacles is None or a_rl is None:
            skipped += 1
        else:
            t0 = time.perf_counter()
            if mode == "dynamic":
                w = weights if weights is not None and weights.shape == default_w.shape else default_w
                default_weight_steps += w is default_w
                result = shield.solve(a_rl, obstacles, w)
            else:
                result = shield.solve(a_rl, obstacles)
            solve_s.append(time.perf_counter() - t0)
            shielded.append(np.asarray(result.action, dtype=np.float64).reshape(2))
            recorded.append(convert.twist_to_vel(msg))
    n = len(recorded)
    d = np.abs(np.array(shielded) - np.array(recorded)) if n else np.zeros((0, 2))
    stat = (lambda f, col: float(f(d[:, col])) if n else 0.0)
    return {"file": path, "mode": mode, "steps": n, "skipped": skipped,
            "mean_abs_dv": stat(np.mean, 0), "max_abs_dv": stat(np.max, 0),
            "mean_abs_dw": stat(np.mean, 1), "max_abs_dw": stat(np.max, 1),
            "frac_differ": float(np.mean(np.any(d > DIFF_TOL, axis=1))) if n else 0.0,
            "default_weight_steps": int(default_weight_steps),
            "mean_solve_ms": float(np.mean(solve_s) * 1e3) if solve_s else 0.0,
            "complete": info.complete}


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------

def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dynshield replay", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="\n".join(__doc__.splitlines()[1:]))
    p.add_argument("file", help="an .mcap recording (a .mcap.tmp left by a crash works too)")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--info", action="store_true", help="print topics, counts, duration, run metadata, events")
    what.add_argument("--reshield", action="store_true", help="re-run the shield offline on the recorded inputs")
    p.add_argument("--json", action="store_true", help="--info: print one JSON object instead")
    p.add_argument("--mode", choices=("tuned", "dynamic"), default="tuned", help="--reshield: which shield")
    p.add_argument("--config", nargs="+", default=[], metavar="YAML",
                   help="--reshield: config files overlaid on the recorded config")
    p.add_argument("--rate", type=finite_float, default=1.0, help="playback speed factor (default 1)")
    p.add_argument("--loop", action="store_true", help="start over at the end")
    p.add_argument("--topics", nargs="+", metavar="TOPIC", help="play only these topics")
    p.add_argument("--start-offset", type=finite_float, default=0.0, metavar="S", help="skip the first S seconds")
    p.add_argument("--no-clock", dest="clock", action="store_false", help="do not publish /clock")
    p.add_argument("--delay", type=finite_float, default=0.5, metavar="S",
                   help="wait S seconds before playing so subscribers are discovered (default 0.5)")
    return p


def _stderr(text: str) -> None:
    print(f"warning: {text}; using the messages before it", file=sys.stderr)


def longest_gap(messages: Sequence[RawMessage]) -> tuple[int, int]:
    """(longest time between consecutive messages, the time it starts at) in ns; (0, 0) for < 2."""
    return max(((b.t_ns - a.t_ns, a.t_ns) for a, b in zip(messages, messages[1:])), default=(0, 0))


def play_file(args: argparse.Namespace) -> int:
    import rclpy  # noqa: PLC0415

    context = rclpy.Context()  # its own, so the CLI works inside a process that uses ROS already
    rclpy.init(context=context)
    node = rclpy.create_node("dynshield_replay", context=context)
    try:
        player = RecordingPlayer(node, args.file, rate=args.rate, topics=args.topics,
                                 start_offset_s=args.start_offset, loop=args.loop, clock=args.clock,
                                 on_problem=_stderr)
        if player.skipped:
            print(f"warning: not played (not CDR-encoded ROS messages): {', '.join(player.skipped)}", file=sys.stderr)
        gap_ns, at_ns = longest_gap(player.messages)
        if gap_ns / args.rate > 60e9:  # a recording's clock that jumped: say so rather than sit silent
            print(f"warning: no message for {gap_ns * 1e-9:.6g} s after t={at_ns * 1e-9:.6g} s; play waits "
                  f"{gap_ns * 1e-9 / args.rate:.6g} s there (Ctrl-C stops)", file=sys.stderr)
        print(f"playing {len(player.messages)} messages on {len(player.publishers)} topics "
              f"at rate {args.rate:g}{' (loop)' if args.loop else ''}; Ctrl-C stops", flush=True)
        time.sleep(max(0.0, args.delay))
        stop = threading.Event()
        try:
            stats = player.play(stop)
        except KeyboardInterrupt:
            stop.set()
            stats = PlayStats(stopped=True)
        player.wait_for_acks()
        print(json_line({"published": stats.published, "per_topic": stats.per_topic, "loops": stats.loops,
                          "wall_s": round(stats.wall_s, 3), "stopped": stats.stopped}, sort_keys=True))
        return 0
    finally:
        node.destroy_node()
        context.try_shutdown()


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.info:
            info = read_info(args.file)
            print(json_line(info_dict(info), sort_keys=True, default=str) if args.json else format_info(info))
            return 0
        if args.reshield:
            cfg = recorded_config(read_info(args.file), args.config)
            res = reshield(args.file, args.mode, cfg, on_problem=_stderr)
            print(f"re-shielded {res['steps']} /cmd_vel steps with the {args.mode} shield "
                  f"({res['skipped']} skipped without inputs, {res['default_weight_steps']} with default weights)")
            print(f"|dv|: mean {res['mean_abs_dv']:.4f} max {res['max_abs_dv']:.4f} m/s   "
                  f"|dw|: mean {res['mean_abs_dw']:.4f} max {res['max_abs_dw']:.4f} rad/s   "
                  f"differ > {DIFF_TOL:g}: {100 * res['frac_differ']:.1f} %")
            print(json_line(res, sort_keys=True))
            return 0
        return play_file(args)
    except (RecordingError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
