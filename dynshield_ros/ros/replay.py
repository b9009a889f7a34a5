"""Playing an MCAP recording on its ROS topics with its original timing (and /clock), as
`ros2 bag play --clock` does; used by `dynshield replay` and `replay_node`."""
from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from . import convert
from .qos import SENSOR_QOS
from .recording import (
    RawMessage,
    CLOCK_TOPIC,
    RecordingError,
    iter_raw,
    message_class,
    qos_from_yaml,
    read_info,
)

# ---------------------------------------------------------------------------------------------
# Playback
# ---------------------------------------------------------------------------------------------

@dataclass
class PlayStats:
    published: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    loops: int = 0
    wall_s: float = 0.0
    stopped: bool = False


class RecordingPlayer:
    """Publishes a recording's messages on `node` with their original timing.

    rate: playback speed factor (2 = twice as fast); topics: only these (None = all);
    start_offset_s: skip the first seconds of the recording; loop: start over at the end;
    clock: publish /clock with the recorded time (recorded /clock messages are then not replayed).
    Raises ValueError for bad arguments or an unknown topic, RecordingError for an unreadable file.
    """

    def __init__(self, node, path: str, *, rate: float = 1.0, topics: Sequence[str] | None = None,
                 start_offset_s: float = 0.0, loop: bool = False, clock: bool = True,
                 on_problem: Callable[[str], None] | None = None) -> None:
        from rclpy.qos import QoSProfile  # noqa: PLC0415
        from rosgraph_msgs.msg import Clock  # noqa: PLC0415

        if not rate > 0:
            raise ValueError(f"rate={rate}: expected > 0")
        if not start_offset_s >= 0:
            raise ValueError(f"start_offset={start_offset_s}: expected >= 0 seconds")
        self.node, self.path, self.rate, self.loop, self.clock = node, path, float(rate), bool(loop), bool(clock)
        self.problem: str | None = None
        self.progress: PlayStats | None = None

        def problem(text: str) -> None:
            self.problem = text
            (on_problem or (lambda t: node.get_logger().warning(t + "; playing what was read")))(text)

        info = read_info(path)
        everything = list(iter_raw(path, on_problem=problem))
        recorded = {t: i.type for t, i in info.topics.items()}
        # only CDR-encoded ROS messages can be played; other channels (JSON, no schema) are skipped
        self.skipped = sorted(t for t, i in info.topics.items() if i.encoding != "cdr" or not i.type)
        if topics:
            unknown = sorted(set(topics) - set(recorded))
            if unknown:
                raise ValueError(f"topics {unknown} are not in {path}; it has {sorted(recorded)}")
            foreign = sorted(set(topics) & set(self.skipped))
            if foreign:
                raise ValueError(f"topics {foreign} of {path} are not CDR-encoded ROS messages: they cannot be played")
        wanted = (set(topics) if topics else set(recorded)) - set(self.skipped)
        if self.clock:
            wanted.discard(CLOCK_TOPIC)
        t0 = min((m.t_ns for m in everything), default=0)
        self.start_ns = t0 + round(start_offset_s * 1e9)
        # stable sort: equal times keep the order they were recorded in
        self.messages: list[RawMessage] = sorted(
            (m for m in everything if m.topic in wanted and m.t_ns >= self.start_ns), key=lambda m: m.t_ns)
        self.publishers = {}
        for topic in sorted({m.topic for m in self.messages}):
            qos = SENSOR_QOS if topic == "/scan" else qos_from_yaml(info.topics[topic].offered_qos_profiles)
            try:
                cls = message_class(recorded[topic])
            except RecordingError as exc:
                raise RecordingError(f"{path}: topic {topic}: {exc}") from None
            self.publishers[topic] = node.create_publisher(cls, topic, qos)
        self._clock_type = Clock
        self.clock_pub = node.create_publisher(Clock, CLOCK_TOPIC, QoSProfile(depth=10)) if self.clock else None

    def wait_for_subscribers(self, timeout_s: float, topics: Sequence[str] | None = None) -> bool:
        """Wait until each of `topics` (default: all played) has a matched subscriber."""
        pubs = [self.publishers[t] for t in (topics or self.publishers)]
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if all(p.get_subscription_count() > 0 for p in pubs):
                return True
            time.sleep(0.01)
        return all(p.get_subscription_count() > 0 for p in pubs)

    def wait_for_acks(self, timeout_s: float = 1.0) -> bool:
        """Wait until reliable subscribers have acknowledged everything (call before shutting
        down, or the last messages may never arrive)."""
        from rclpy.duration import Duration  # noqa: PLC0415

        pubs = [*self.publishers.values(), *([self.clock_pub] if self.clock_pub else [])]
        return all(p.wait_for_all_acked(Duration(seconds=timeout_s)) for p in pubs)

    def play(self, stop: threading.Event | None = None) -> PlayStats:
        """Publish everything (again and again with loop) until done or `stop` is set."""
        stop = stop or threading.Event()
        stats = self.progress = PlayStats()  # live: a node reports it while playing
        t_start = time.monotonic()
        while self.messages and not stop.is_set():
            base_wall, last_clock = time.monotonic(), None
            for m in self.messages:
                delay = base_wall + (m.t_ns - self.start_ns) * 1e-9 / self.rate - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    break
                if self.clock_pub is not None and m.t_ns != last_clock:
                    last_clock = m.t_ns
                    self.clock_pub.publish(self._clock_type(clock=convert.ns_to_stamp(m.t_ns)))
                self.publishers[m.topic].publish(m.data)
                stats.published += 1
                stats.per_topic[m.topic] = stats.per_topic.get(m.topic, 0) + 1
            else:
                stats.loops += 1
                if self.loop:
                    continue
            break
        stats.stopped = stop.is_set()
        stats.wall_s = time.monotonic() - t_start
        return stats


