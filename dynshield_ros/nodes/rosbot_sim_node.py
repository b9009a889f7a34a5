"""rosbot_sim_node: the PyBullet world standing in for the ROSbot XL, its lidar and its tracker.

Publishes /scan (SensorDataQoS, frame `laser`), /odom (odom → base_link), /goal_pose (transient
local), /clock (sim time) and /episode/events (see `event_fields`); obeys /cmd_vel (Twist or
TwistStamped).

Modes:
- `realtime`: one world step per dt of wall time with the latest command (zero if older than
  `cmd_timeout_s`).
- `lockstep`: one step as soon as a command arrives after the latest scan was published; sim time
  advances exactly dt per step, so a run is deterministic and as fast as the nodes in the loop.
  Until the loop's first command, the first observation is published again every
  `lockstep_timeout_s` of wall time: a node whose subscription discovery had not yet matched
  missed it. After that the simulator waits for the loop as long as it takes (and says so):
  stepping on its own would let a late answer drive the next state. With TwistStamped commands
  (`cmd_vel_stamped:=true`, the shield's `cmd_vel_stamp:=scan`) only a command stamped with the
  latest observation's stamp steps it: a late second answer to a repeated first observation, or a
  watchdog's stop, is ignored (counted as `stale_cmd`); a tick the loop does not answer then
  waits until it does. A plain Twist does not say which observation it answers: then a first
  tick slower than `lockstep_timeout_s` is answered twice and the second answer steps the
  simulator.

`robot_profile:=true` (realtime only; with the robot's parameters file, config/rosbot_xl.yaml)
publishes what the ROSbot XL's drivers do instead: odometry on the profile's `topics.odom`, scans
from a lidar mounted as the profile says (`lidar_yaw_offset_rad`, `lidar_offset_xy_m`, frame
`frames.scan` or `frames.laser`), stamped with the wall clock, no /clock and no goals of its own
(goals come from the user on /goal_pose). There are no episodes: no reset on a goal, when stuck
or at a time limit; a step that would collide is not taken (the robot stops at the obstacle, the
collision is counted, logged and an ERROR on /diagnostics).
"""
from __future__ import annotations

import math
import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import LaserScan
from std_msgs.msg import String

from ..core.world import StepResult, World
from ..ros import convert, diagnostics, parameters, qos
from ..ros.run import run_node


def event_fields(event: str, res: StepResult, world: World) -> dict:
    """What an /episode/events message of `event` says besides its name, step and time: the pose
    and the goal, which for `goal_reached` is the goal reached (the new one is `next_goal`), and for
    `reset` the new episode's obstacles."""
    xy = lambda a: [round(float(x), 4) for x in a]  # noqa: E731
    out = {"pose": xy(res.pose), "goal": xy(res.goal)}
    if event == "goal_reached" and res.reached_goal is not None:
        out.update(goal=xy(res.reached_goal), next_goal=xy(res.goal))
    if event == "reset":
        out["obstacles"] = world.obstacles()
    return out


class RosbotSimNode(parameters.ParameterNode):
    def __init__(self, **kwargs):
        super().__init__("rosbot_sim", **kwargs)
        self.cfg = parameters.declare_config(self, ("robot", "lidar", "world"))
        d = parameters.describe
        self.mode = self.declare_parameter("mode", "realtime", d("mode", "realtime (5 Hz wall clock) or lockstep")).value
        if self.mode not in ("realtime", "lockstep"):
            raise ValueError(f"parameter mode={self.mode!r}: expected 'realtime' or 'lockstep'")
        self.seed = int(self.declare_parameter("seed", 0, d("seed", "seed of the first episode; -1 = random", -1, 2**31 - 1)).value)
        self.lockstep_timeout_s = float(self.declare_parameter(
            "lockstep_timeout_s", 2.0, d("lockstep_timeout_s", "lockstep: wall time without a first command before the first observation is published again", 0.001, 60.0)).value)
        self.cmd_timeout_s = float(self.declare_parameter(
            "cmd_timeout_s", 0.5, d("cmd_timeout_s", "realtime: a command older than this is treated as zero", 0.01, 10.0)).value)
        self.stamped = bool(self.declare_parameter("cmd_vel_stamped", False, d("cmd_vel_stamped", "subscribe TwistStamped instead of Twist")).value)
        self.goal_every_tick = bool(self.declare_parameter("goal_every_tick", False, d("goal_every_tick", "publish /goal_pose every step, not only when it changes (lockstep graphs)")).value)
        self.min_scan_subscribers = int(self.declare_parameter("min_scan_subscribers", 0, d("min_scan_subscribers", "publish the first observation only once /scan has this many subscribers and /cmd_vel a publisher", 0, 100)).value)
        self.reset_settle_s = float(self.declare_parameter("reset_settle_s", 0.01, d("reset_settle_s", "wall time between the 'reset' event and the new episode's first observation", 0.0, 1.0)).value)
        self.max_episodes = int(self.declare_parameter("max_episodes", 0, d("max_episodes", "stop stepping after this many episodes; 0 = never", 0, 10**9)).value)
        self.robot_profile = bool(self.declare_parameter("robot_profile", False, d(
            "robot_profile", "publish as the real robot's drivers do (wall-clock stamps, the profile's odometry topic "
            "and lidar mounting, no own goals, no episodes); realtime only")).value)
        if self.robot_profile and self.mode != "realtime":
            raise ValueError(f"parameter mode={self.mode!r}: robot_profile:=true runs in realtime only")
        self.mount = parameters.declare_lidar_mount(self) if self.robot_profile else None
        topic = lambda name, default: self.declare_parameter(f"topics.{name}", default, d(f"topics.{name}", f"topic for {name}")).value  # noqa: E731
        frame = lambda name, default: self.declare_parameter(f"frames.{name}", default, d(f"frames.{name}", f"frame id of {name}")).value  # noqa: E731
        self.frames = {k: frame(k, v) for k, v in (("odom", "odom"), ("base", "base_link"), ("laser", "laser"))}

        self.pub_scan = self.create_publisher(LaserScan, topic("scan", "/scan"), qos.SENSOR_QOS)
        self.pub_odom = self.create_publisher(Odometry, topic("odom", "/odom"), qos.ODOM_QOS)
        goal_topic, clock_topic = topic("goal", "/goal_pose"), topic("clock", "/clock")
        self.pub_goal = None if self.robot_profile else self.create_publisher(PoseStamped, goal_topic, qos.GOAL_QOS)
        self.pub_clock = None if self.robot_profile else self.create_publisher(Clock, clock_topic, 10)
        self.pub_events = self.create_publisher(String, topic("events", "/episode/events"), qos.EVENTS_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_subscription(convert.twist_type(self.stamped), topic("cmd_vel", "/cmd_vel"), self._on_cmd, qos.CMD_QOS)

        self.world = World(self.cfg)
        self.dt_ns = int(round(self.cfg.robot.dt_s * 1e9))
        self.sim_steps = 0
        self.episodes = 0
        self.counts = {"goal_reached": 0, "collision": 0, "stuck": 0, "time_limit": 0, "rejected_cmd": 0,
                       "republished": 0, "stale_cmd": 0}
        self.blocked = False  # robot profile: the last step was refused (it would have collided)
        self.cmd = np.zeros(2)
        self.cmd_wall = -math.inf
        self.waiting_since = None  # lockstep: wall time the latest scan was published
        self.obs_ns: int | None = None  # sim time [ns] the latest observation is stamped with
        self._last_goal = None
        self._pending_reset = None
        self.cmd_topic = self.get_parameter("topics.cmd_vel").value
        self._first = self.world.reset(None if self.seed < 0 else self.seed)
        self.episodes = 1
        self._started_at = None
        self._start_timer = self.create_timer(0.05, self._maybe_start)  # constructing publishes nothing
        if self.mode == "realtime":
            self.create_timer(self.cfg.robot.dt_s, self._on_realtime_tick)
        else:
            self.create_timer(min(0.01, self.lockstep_timeout_s / 4), self._on_lockstep_timer)
        self.create_timer(1.0, self._publish_diagnostics)

    def _maybe_start(self) -> None:
        """Publish the first observation once the loop's nodes are connected (then 0.5 s to settle)."""
        ready = self.pub_scan.get_subscription_count() >= self.min_scan_subscribers and \
            (self.min_scan_subscribers == 0 or self.count_publishers(self.cmd_topic) > 0)
        if not ready:
            return
        now = time.monotonic()
        if self._started_at is None and self.min_scan_subscribers:
            self._started_at = now
            return
        if self._started_at is not None and now - self._started_at < 0.5:
            return
        self._start_timer.cancel()
        if self.robot_profile:
            self._publish_robot(self.world.pose, np.zeros(2))
            return
        self._publish(self._first)

    # ----- time ---------------------------------------------------------------------------------
    def close(self) -> None:
        self.world.close()

    def sim_time_ns(self) -> int:
        return self.sim_steps * self.dt_ns

    # ----- inputs -------------------------------------------------------------------------------
    def _on_cmd(self, msg) -> None:
        stamp_ns = convert.stamp_to_ns(msg.header.stamp) if self.stamped else None
        if self.mode == "lockstep" and self.stamped and stamp_ns != self.obs_ns:
            self.counts["stale_cmd"] += 1
            self.get_logger().warn(f"ignored a /cmd_vel stamped {stamp_ns * 1e-9:.3f} s: "
                                   f"lockstep steps only on the answer to the latest observation (stamped "
                                   f"{(self.obs_ns or 0) * 1e-9:.3f} s; the shield's cmd_vel_stamp must be scan)",
                                   throttle_duration_sec=5.0)
            return
        vel = convert.twist_to_vel(msg)
        if not np.all(np.isfinite(vel)):
            self.counts["rejected_cmd"] += 1
            self.get_logger().warn(f"rejected non-finite /cmd_vel {vel.tolist()}: treated as zero",
                                   throttle_duration_sec=1.0)
            vel = np.zeros(2)
        self.cmd = self.world.clip_command(float(vel[0]), float(vel[1]))
        self.cmd_wall = time.monotonic()
        if self.mode == "lockstep" and self.waiting_since is not None and self._start_timer.is_canceled():
            self._advance(self.cmd)

    def _on_realtime_tick(self) -> None:
        if not self._start_timer.is_canceled():
            return
        fresh = time.monotonic() - self.cmd_wall <= self.cmd_timeout_s
        self._advance(self.cmd if fresh else np.zeros(2))

    def _on_lockstep_timer(self) -> None:
        if self.waiting_since is None or time.monotonic() - self.waiting_since <= self.lockstep_timeout_s:
            return
        if self.sim_steps == 0:
            self.counts["republished"] += 1
            self.get_logger().warn(f"no command {self.lockstep_timeout_s} s after the first observation: "
                                   "publishing it again (a node may have missed it)", throttle_duration_sec=5.0)
            self._publish(self._first, events=False)  # before any step it is the only observation
        else:
            stale = f" ({self.counts['stale_cmd']} stamped for another observation ignored so far)" \
                if self.counts["stale_cmd"] else ""
            self.get_logger().warn(f"waiting {time.monotonic() - self.waiting_since:.1f} s for the command for sim "
                                   f"time {self.sim_time_ns() * 1e-9:.1f} s{stale}", throttle_duration_sec=10.0)

    # ----- stepping -----------------------------------------------------------------------------
    def _advance(self, cmd: np.ndarray) -> None:
        if self._pending_reset is not None:  # the new episode's first observation is not out yet
            return
        if self.max_episodes and self.episodes > self.max_episodes:
            return
        self.waiting_since = None
        if self.robot_profile:
            self._advance_robot(cmd)
            return
        res = self.world.step(float(cmd[0]), float(cmd[1]))
        self.sim_steps += 1
        for e in res.events:
            if e in self.counts:
                self.counts[e] += 1
        if res.terminated or res.truncated:
            # The state that ends the episode is announced on /episode/events (with its pose) but
            # not published as an observation: nothing acts on it (as in the in-process loop), and
            # every tick then has exactly one /odom, /goal_pose and /scan.
            self._publish(res, observation=False)
            self.episodes += 1
            if self.max_episodes and self.episodes > self.max_episodes:
                return
            reset = self.world.reset()
            self._publish(reset, observation=False)  # the "reset" event first, then after a
            self._pending_reset = reset              # moment the new episode's first observation
            self._reset_timer = self.create_timer(self.reset_settle_s, self._publish_reset_observation)
        else:
            self._publish(res)

    def _advance_robot(self, cmd: np.ndarray) -> None:
        """One step as the robot: the world's episode bookkeeping (goals, stuck, time limit) is not
        used; a step that would collide is undone, so the robot stands at the obstacle."""
        before = self.world.pose.copy()
        res = self.world.step(float(cmd[0]), float(cmd[1]))
        self.sim_steps += 1
        self.world.still_steps, self.world.steps = 0, 0  # no stuck or time-limit end on a robot
        self.blocked = "collision" in res.events
        if self.blocked:
            self.world.pose = before
            self.counts["collision"] += 1
            self.get_logger().error(f"collision: the command (v={cmd[0]:.2f} m/s, ω={cmd[1]:.2f} rad/s) would hit an "
                                    f"obstacle at pose {np.round(before, 3).tolist()}; the robot stops there",
                                    throttle_duration_sec=1.0)
            self.pub_events.publish(convert.event_msg("collision", step=self.sim_steps,
                                                     pose=[round(float(x), 4) for x in before]))
        vel = np.zeros(2) if self.blocked else res.velocity
        self._publish_robot(self.world.pose, vel)

    def _publish_robot(self, pose: np.ndarray, vel: np.ndarray) -> None:
        """Odometry and the mounted lidar's scan, stamped with the wall clock."""
        stamp = self.get_clock().now().to_msg()
        m = self.mount
        ranges = self.world.lidar((m.xy_m[0], m.xy_m[1], m.yaw_rad))
        self.pub_odom.publish(convert.make_odom_msg(pose, vel, stamp, self.frames["odom"], self.frames["base"]))
        self.pub_scan.publish(convert.make_scan_msg(ranges, stamp, m.frame or self.frames["laser"], self.cfg))

    def _publish_reset_observation(self) -> None:
        """Nodes drop per-episode state (the shield's warm start) on "reset"; giving the event a
        head start over the observation keeps a lockstep run deterministic."""
        self.destroy_timer(self._reset_timer)
        res, self._pending_reset = self._pending_reset, None
        self._publish(res, events=False)

    def _publish(self, res: StepResult, events: bool = True, observation: bool = True) -> None:
        ns = self.sim_time_ns()
        stamp = convert.ns_to_stamp(ns)
        self.pub_clock.publish(Clock(clock=stamp))
        for e in res.events if events else ():
            self.pub_events.publish(convert.event_msg(e, sim_time_s=ns * 1e-9, step=res.step, episode=self.world.episode,
                                                     **event_fields(e, res, self.world)))
        if not observation:
            return
        goal = tuple(np.round(res.goal, 9))
        if goal != self._last_goal or self.goal_every_tick:
            self.pub_goal.publish(convert.make_goal_msg(res.goal, stamp, self.frames["odom"]))
            self._last_goal = goal
        self.pub_odom.publish(convert.make_odom_msg(res.pose, res.velocity, stamp, self.frames["odom"], self.frames["base"]))
        self.pub_scan.publish(convert.make_scan_msg(res.ranges, stamp, self.frames["laser"], self.cfg))
        self.obs_ns = ns
        if self.mode == "lockstep":
            self.waiting_since = time.monotonic()

    def _publish_diagnostics(self) -> None:
        if self.robot_profile:
            level, text = ((diagnostics.ERROR, "collision: the last command would have hit an obstacle; stopped")
                           if self.blocked else (diagnostics.OK, "robot profile, realtime"))
        else:
            level, text = diagnostics.OK, f"{self.mode}, episode {self.world.episode}"
        st = diagnostics.diagnostic("rosbot_sim", level, text,
                               {"sim_time_s": self.sim_time_ns() * 1e-9, "steps": self.sim_steps,
                                "env": self.cfg.world.env, **self.counts})
        self.pub_diag.publish(diagnostics.diagnostic_array(self.get_clock().now().to_msg(), [st]))


def main(args=None) -> int:
    return run_node(RosbotSimNode, __doc__, args)


if __name__ == "__main__":
    sys.exit(main())
