"""MCAP recording of training episodes: the trainer's EpisodeSink in ROS messages.

Ticks are kept in memory during an episode; when it ends, the episode is written (to a .tmp file,
renamed when complete) if it is every k-th episode counting from the first (1, 1 + k, 1 + 2k, …)
or ended in a collision. A crash therefore loses
at most the episode in progress. Topics and types are those of the node graph (DESIGN §3), at sim
time, so a training episode replays and re-shields like a demo recording.
"""
from __future__ import annotations

import json
import os
from typing import Any

from std_msgs.msg import Float32MultiArray, MultiArrayDimension

from ..core.config import Config
from . import convert
from .recording import EpisodeRecorder


def tick_messages(record: dict, cfg: Config, prev_goal: Any = None):
    """(topic, msg, t_ns) of one tick record of core.train / the demo, in publish order."""
    t = int(record["t_ns"])
    stamp = convert.ns_to_stamp(t)
    out = []
    goal = tuple(round(float(x), 9) for x in record["goal"])
    if goal != prev_goal:
        out.append(("/goal_pose", convert.make_goal_msg(record["goal"], stamp), t))
    out.append(("/odom", convert.make_odom_msg(record["pose"], record["velocity"], stamp), t))
    out.append(("/scan", convert.make_scan_msg(record["ranges"], stamp, "laser", cfg), t))
    a = record["a_rl_vel"]
    out.append(("/task/cmd_vel", convert.make_twist(float(a[0]), float(a[1])), t))
    if record.get("weights") is not None:
        w = [float(x) for x in record["weights"]]
        msg = Float32MultiArray(data=w)
        msg.layout.dim = [MultiArrayDimension(label="r_v,r_w,w_1..w_M", size=len(w), stride=len(w))]
        out.append(("/shield/weights", msg, t))
    u = record["applied"]
    out.append(("/cmd_vel", convert.make_twist(float(u[0]), float(u[1])), t))
    te = int(record.get("events_t_ns", t))
    for e in record.get("events", []):
        out.append(("/episode/events", convert.event_msg(e, step=int(record["step"]), sim_time_s=te * 1e-9), te))
    return out, goal


class TrainingRecorder:
    """EpisodeSink that writes selected episodes (`selects`) to `folder/episode_<n>.mcap`."""

    def __init__(self, folder: str, every_k: int = 50, record_collisions: bool = True):
        if every_k < 1:
            raise ValueError(f"every_k={every_k}: expected >= 1")
        self.folder, self.every_k, self.record_collisions = folder, int(every_k), record_collisions
        self.run_metadata: dict = {}
        self.cfg: Config | None = None
        self._ticks: list[dict] = []
        self._start_step = 0
        self.written: list[str] = []

    def selects(self, episode: int, events: list[str]) -> bool:
        """Whether episode `episode` (the world's count, from 1) with end `events` is recorded: the
        first, every every_k-th after it, and (record_collisions) every one ending in a collision."""
        return (episode - 1) % self.every_k == 0 or (self.record_collisions and "collision" in events)

    def plan(self) -> str:
        """What will be recorded, in one sentence (said when training starts)."""
        k = self.every_k
        which = "every episode" if k == 1 else f"episodes 1, {1 + k}, {1 + 2 * k}, … (every {k})"
        if self.record_collisions and k > 1:
            which += " and every episode that ends in a collision"
        return f"recording {which} to {self.folder}/episode_<n>.mcap, each written when it ends"

    def set_run_metadata(self, info: dict) -> None:
        from ..core.config import from_dict, typed_sections  # noqa: PLC0415

        self.run_metadata = info
        self.cfg = from_dict(typed_sections(info["config"]))

    def begin_episode(self, episode: int, step: int) -> None:
        self._ticks = []
        self._start_step = step

    def tick(self, record: dict) -> None:
        self._ticks.append(record)

    def end_episode(self, episode: int, step: int, events: list[str]) -> None:
        ticks, self._ticks = self._ticks, []
        if not ticks or self.cfg is None:
            return
        if not self.selects(episode, events):
            return
        path = os.path.join(self.folder, f"episode_{episode:06d}.mcap")
        meta = {k: self.run_metadata.get(k) for k in ("method", "env", "seed", "code_version")}
        meta.update(episode=episode, step_start=self._start_step + 1, step_end=step,
                    config=json.dumps(self.run_metadata.get("config", {}), default=str))
        rec = EpisodeRecorder(record_clock=True)
        rec.begin_episode(path, meta)
        goal = None
        try:
            for r in ticks:
                msgs, goal = tick_messages(r, self.cfg, goal)
                for topic, msg, t in msgs:
                    rec.write(topic, msg, t)
        except BaseException:
            rec.abort_episode()
            raise
        all_events = [{"type": e, "step": int(r["step"])} for r in ticks for e in r.get("events", [])]
        self.written.append(rec.end_episode(all_events, step_end=step, episode=episode))

    def close(self) -> None:
        self._ticks = []
