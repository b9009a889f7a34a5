"""replay_node: publishes an MCAP recording's topics with their original timing (like `ros2 bag play`).

    ros2 run dynshield_ros replay_node --ros-args -p path:=FILE [-p rate:=2.0] [-p loop:=true]
        [-p topics:="['/scan', '/cmd_vel']"] [-p start_offset:=3.5] [-p clock:=false] [-p delay:=0.5]

Publishes /clock with the recorded sim time unless clock is false. Shuts down when playback ends
(never with loop). A damaged file is logged and what could be read of it is played (WARN on
/diagnostics, which reports the progress once a second of wall time).
"""
from __future__ import annotations

import threading

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.parameter import Parameter

from ..ros import diagnostics, parameters
from ..ros.recording import RecordingError
from ..ros.replay import RecordingPlayer
from ..ros.run import run_node


def declare(node) -> dict:
    """Declare replay_node's parameters on `node` (also what `dynshield params` lists); their values."""
    d = parameters.describe
    v = {"path": node.declare_parameter("path", "", d("path", "the .mcap recording to play")).value,
         "rate": float(node.declare_parameter("rate", 1.0, d("rate", "playback speed factor", 0.001, 1000.0)).value),
         "loop": bool(node.declare_parameter("loop", False, d("loop", "start over at the end")).value),
         "topics": list(node.declare_parameter("topics", Parameter.Type.STRING_ARRAY,
                                               d("topics", "play only these topics (unset: all)")).value or []),
         "start_offset": float(node.declare_parameter(
             "start_offset", 0.0, d("start_offset", "skip the first seconds", 0.0, 1e9)).value),
         "clock": bool(node.declare_parameter("clock", True, d("clock", "publish /clock with the recorded time")).value),
         "delay": float(node.declare_parameter(
             "delay", 0.5, d("delay", "seconds to wait before playing so subscribers are discovered", 0.0, 3600.0)).value)}
    return v


class ReplayNode(parameters.ParameterNode):
    def __init__(self, **kwargs):
        super().__init__("replay", **kwargs)
        v = declare(self)
        path, rate, loop, topics, offset, clock = v["path"], v["rate"], v["loop"], v["topics"], v["start_offset"], v["clock"]
        self.delay_s = v["delay"]
        if not path:
            raise ValueError("parameter path is empty: expected -p path:=FILE.mcap")
        try:
            self.player = RecordingPlayer(self, path, rate=rate, topics=topics or None,
                                          start_offset_s=offset, loop=loop, clock=clock)
        except RecordingError as exc:
            raise ValueError(str(exc)) from None
        self.get_logger().info(f"playing {len(self.player.messages)} messages of {path} on "
                               f"{sorted(self.player.publishers)} at rate {rate:g}")
        self.stats = None
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        # steady: the node's own clock follows the /clock it publishes
        self.create_timer(1.0, self._publish_diagnostics, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="replay", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        if self._stop.wait(self.delay_s):
            return
        self._publish_diagnostics()
        self.stats = self.player.play(self._stop)
        if not self._stop.is_set():
            self._publish_diagnostics()  # the final count (a playback shorter than a second has no other)
            self.player.wait_for_acks()
            self.pub_diag.wait_for_all_acked(Duration(seconds=1.0))
            self.get_logger().info(f"done: {self.stats.published} messages in {self.stats.wall_s:.2f} s")
            self.context.try_shutdown()  # ends spin in main()

    def _publish_diagnostics(self) -> None:
        p = self.player
        live = p.progress
        values = {"path": p.path, "messages": len(p.messages), "published": live.published if live else 0,
                  "loops": live.loops if live else 0, "rate": p.rate, "skipped_topics": ",".join(p.skipped)}
        state = "waiting to play" if live is None else "done" if self.stats is not None else "playing"
        level, text = (diagnostics.WARN, f"{state}; damaged recording, playing what was read: {p.problem}") \
            if p.problem else (diagnostics.OK, state)
        self.pub_diag.publish(diagnostics.diagnostic_array(
            self.get_clock().now().to_msg(), [diagnostics.diagnostic(self.get_name(), level, text, values)]))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


def main(args=None) -> int:
    return run_node(ReplayNode, __doc__, args)


if __name__ == "__main__":
    raise SystemExit(main())
