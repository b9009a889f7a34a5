"""trainer_node: the training loop of `dynshield train` inside a ROS node.

    ros2 run dynshield_ros trainer_node --ros-args -p method:=ours -p env:=env1 -p seed:=0 \\
        -p steps:=200000 -p out:=runs/env1/ours/0 [-p resume:=true] [-p record_every:=50] \\
        [-p steps_per_callback:=50] [-p topics.events:=/episode/events]

Training runs in-process, faster than real time (not through topics), a chunk of steps per timer
callback; progress goes to /diagnostics, the episodes' events (reset, goal_reached, collision,
stuck, time_limit; JSON with step and sim_time_s) to /episode/events, and the first episode, every
k-th after it and every episode that ends in a collision are recorded as MCAP under <out>/recordings. The node shuts
down when training ends. The events reset a running shield's warm start and supervisor's smoother:
train on another ROS_DOMAIN_ID than a robot's, or move topics.events.
"""
from __future__ import annotations

import sys

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import String

from ..core.config import ENVIRONMENTS
from ..core.pipeline import METHODS
from ..core.train import make_trainer
from ..ros import convert, diagnostics, parameters, qos
from ..ros.run import run_node
from ..ros.train_record import TrainingRecorder


class EventSink:
    """EpisodeSink that publishes the episodes' events, then hands on to the recorder (if any).
    Until `live` (set once the trainer has started), an episode begun is a resumed one: no reset."""

    def __init__(self, publisher, sim_time_s, then=None):
        self.pub, self.sim_time_s, self.then = publisher, sim_time_s, then
        self.live = False

    def begin_episode(self, episode: int, step: int) -> None:
        if self.live:
            self.pub.publish(convert.event_msg("reset", episode=int(episode), step=int(step),
                                              sim_time_s=float(self.sim_time_s())))
        if self.then is not None:
            self.then.begin_episode(episode, step)

    def tick(self, record: dict) -> None:
        for e in record.get("events", []):
            self.pub.publish(convert.event_msg(e, step=int(record["step"]),
                                              sim_time_s=int(record.get("events_t_ns", record["t_ns"])) * 1e-9))
        if self.then is not None:
            self.then.tick(record)

    def end_episode(self, episode: int, step: int, events: list[str]) -> None:
        if self.then is not None:
            self.then.end_episode(episode, step, events)


def declare(node) -> dict:
    """Declare trainer_node's parameters on `node` (also what `dynshield params` lists); their values."""
    d = parameters.describe
    p = lambda n, v, text, *r: node.declare_parameter(n, v, d(n, text, *r)).value  # noqa: E731
    v = {"method": p("method", "ours", f"one of {', '.join(METHODS)}"),
         "env": p("env", "env1", f"one of {', '.join(ENVIRONMENTS)}"),
         "seed": int(p("seed", 0, "run seed", 0, 2**31 - 1)),
         "steps": int(p("steps", 200_000, "total env steps", 1, 10**9)),
         "out": p("out", "", "run folder (default runs/<env>/<method>/<seed>)"),
         "resume": bool(p("resume", False, "continue from <out>/checkpoint.pt")),
         "record_every": int(p("record_every", 50, "record the first episode and every k-th after it (0: none; collisions always when > 0)",
                               0, 10**9)),
         "steps_per_callback": int(p("steps_per_callback", 50, "env steps per timer callback", 1, 100_000)),
         "topics.events": p("topics.events", "/episode/events", "topic of the episodes' events")}
    return v


class TrainerNode(parameters.ParameterNode):
    def __init__(self, **kwargs):
        super().__init__("trainer", **kwargs)
        v = declare(self)
        method, env, seed, steps = v["method"], v["env"], v["seed"], v["steps"]
        if method not in METHODS:
            raise ValueError(f"parameter method={method!r}: expected one of {list(METHODS)}")
        if env not in ENVIRONMENTS:
            raise ValueError(f"parameter env={env!r}: expected one of {list(ENVIRONMENTS)}")
        out = v["out"] or f"runs/{env}/{method}/{seed}"
        resume, record_every, events = v["resume"], v["record_every"], v["topics.events"]
        self.chunk = v["steps_per_callback"]
        self.recorder = TrainingRecorder(f"{out}/recordings", every_k=record_every) if record_every > 0 else None
        self.pub_events = self.create_publisher(String, events, qos.EVENTS_QOS)
        self.events = EventSink(self.pub_events, lambda: self.trainer.world.sim_time_s, self.recorder)
        self.trainer = make_trainer(method, env, seed, steps, out, sink=self.events)
        if self.recorder is not None:
            self.recorder.set_run_metadata(self.trainer.run_info())
        self.trainer.start(resume)
        self.events.live = True
        self.last_row: dict = {}
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(0.0, self._train_chunk)
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(f"training {method} on {env}, seed {seed}, {steps} steps → {out}")
        if self.recorder is not None:
            self.get_logger().info(self.recorder.plan())

    def _train_chunk(self) -> None:
        if self.trainer.done:
            return
        row = self.trainer.advance(self.chunk, progress=lambda r: self.last_row.update(r))
        if self.trainer.done:
            self.trainer.save_checkpoint()
            self._publish_diagnostics()
            self.get_logger().info(f"training finished at step {self.trainer.step}: {self.last_row or row}")
            raise SystemExit(0)

    def _publish_diagnostics(self) -> None:
        t = self.trainer
        row = dict(self.last_row)
        row.update(step=t.step, total_steps=t.tcfg.total_steps, method=t.tcfg.method, env=t.cfg.world.env)
        st = diagnostics.diagnostic("trainer", diagnostics.OK, f"step {t.step}/{t.tcfg.total_steps}", row)
        self.pub_diag.publish(diagnostics.diagnostic_array(self.get_clock().now().to_msg(), [st]))

    def close(self) -> None:
        self.trainer.close()


def main(args=None) -> int:
    try:
        return run_node(TrainerNode, __doc__, args)
    except SystemExit as exc:
        rclpy.try_shutdown()
        return int(exc.code or 0)


if __name__ == "__main__":
    sys.exit(main())
