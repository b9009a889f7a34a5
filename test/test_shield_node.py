"""shield_node with rclpy executors: one command per tick, fault injection, fuzzing, latency."""
import itertools
import json
import math
import os
import time

import numpy as np
import pytest
from conftest import unique_domain_id
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Twist
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Odometry, Path
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Float32MultiArray, String
from visualization_msgs.msg import MarkerArray

from dynshield_ros.core.config import default_config
from dynshield_ros.core.pipeline import observe
from dynshield_ros.core.shield import DynamicShield
from dynshield_ros.nodes import shield_node
from dynshield_ros.nodes.shield_node import ShieldNode
from dynshield_ros.ros import convert, diagnostics, qos

CFG = default_config("env1")
R = CFG.robot
PERIOD = CFG.robot.dt_s  # one control period: the bound for every fallback below
W = [1.0, 1.0, 0.3, 0.3, 0.3, 0.3]


@pytest.fixture(scope="module")
def reference():
    """The core shield, for the actions the node must publish (built before a node spins: it takes a second)."""
    sh = DynamicShield(CFG)

    def solve(a_rl, weights):
        sh.reset()
        sectors = observe(np.asarray(ring_ranges(), dtype=np.float32).astype(np.float64), CFG)[1]
        return sh.solve(np.array(a_rl), sectors, np.asarray(weights, dtype=np.float64)).action

    return solve


def ring_ranges(seed=0):
    rng = np.random.default_rng(seed)
    r = np.full(CFG.lidar.n_beams, 4.0)
    r[40:46] = rng.uniform(0.6, 1.0)  # something ahead-right
    r[70:73] = 1.5
    return r


TOPICS = {"scan": "/scan", "odom": "/odom", "task_cmd_vel": "/task/cmd_vel", "weights": "/shield/weights",
          "cmd_vel": "/cmd_vel", "events": "/episode/events", "plan": "/shield/plan", "obstacles": "/shield/obstacles"}
_rigs = itertools.count()


class Rig:
    """A shield node, a probe that plays the rest of the loop, and one executor.

    Topics get a prefix unique to this process and rig: other test processes on the machine may
    share the domain id.
    """

    def __init__(self, ctx, **params):
        pre = f"/t{os.getpid()}_{next(_rigs)}"
        self.t = {k: pre + v for k, v in TOPICS.items()}
        params = {**{f"topics.{k}": v for k, v in self.t.items()}, **params}
        self.name = f"{pre[1:]}/shield"
        self.node = ShieldNode(context=ctx, namespace=pre,
                               parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
        self.probe = Node("probe", context=ctx)
        self.cmds: list[tuple[float, np.ndarray]] = []
        self.diags: list = []
        self.plans, self.markers = [], []
        self.raw_cmds = []
        t = self.t
        self.probe.create_subscription(convert.twist_type(params.get("cmd_vel_stamped", False)), t["cmd_vel"],
                                       self._on_cmd, qos.CMD_QOS)
        self.probe.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        self.probe.create_subscription(Path, t["plan"], self.plans.append, 10)
        self.probe.create_subscription(MarkerArray, t["obstacles"], self.markers.append, 10)
        self.pub = {"scan": self.probe.create_publisher(LaserScan, t["scan"], qos.SENSOR_QOS),
                    "odom": self.probe.create_publisher(Odometry, t["odom"], qos.ODOM_QOS),
                    "task": self.probe.create_publisher(Twist, t["task_cmd_vel"], qos.CMD_QOS),
                    "weights": self.probe.create_publisher(Float32MultiArray, t["weights"], qos.CMD_QOS),
                    "events": self.probe.create_publisher(String, t["events"], qos.EVENTS_QOS)}
        self.ex = SingleThreadedExecutor(context=ctx)
        self.ex.add_node(self.node)
        self.ex.add_node(self.probe)
        self.k = 0
        assert self.spin_until(lambda: all(p.get_subscription_count() > 0 for p in self.pub.values())
                               and self.probe.count_publishers(t["cmd_vel"]) > 0, 10.0)

    def _on_diag(self, m):
        mine = [s for s in m.status if s.name == self.name]
        if mine:
            self.diags.append(mine[0])

    def _on_cmd(self, m):
        self.raw_cmds.append(m)
        self.cmds.append((time.monotonic(), convert.twist_to_vel(m)))

    def spin_until(self, cond, timeout_s):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if cond():
                return True
            self.ex.spin_once(timeout_sec=0.005)
        return cond()

    def spin(self, seconds):
        self.spin_until(lambda: False, seconds)

    def send(self, scan=True, odom=True, task=(0.4, 0.1), weights=W, ranges=None, scan_msg=None):
        """Publish one tick's inputs (as the sim, task agent and supervisor would)."""
        self.k += 1
        stamp = convert.ns_to_stamp(self.k * 200_000_000)
        if odom:
            self.pub["odom"].publish(convert.make_odom_msg(np.zeros(3), np.zeros(2), stamp))
        if scan:
            msg = scan_msg or convert.make_scan_msg(ring_ranges() if ranges is None else ranges, stamp, "laser", CFG)
            self.pub["scan"].publish(msg)
        if task is not None:
            self.pub["task"].publish(convert.make_twist(*task))
        if weights is not None:
            self.pub["weights"].publish(Float32MultiArray(data=[float(x) for x in weights]))

    def tick(self, timeout_s=2.0, **kw):
        """send() and wait for the command it produces; returns it (or None)."""
        n = len(self.cmds)
        self.send(**kw)
        if not self.spin_until(lambda: len(self.cmds) > n, timeout_s):
            return None
        return self.cmds[n][1]

    def run_healthy(self, n=3, **kw):
        for _ in range(n):
            assert self.tick(**kw) is not None

    def first_cmd_after(self, t0):
        return next(((t, a) for t, a in self.cmds if t >= t0), None)

    def diag_values(self, keep_alive=True, **kw):
        """The next /diagnostics of the shield (the loop kept running meanwhile unless told)."""
        n = len(self.diags)
        end = time.monotonic() + 3.0
        while len(self.diags) == n and time.monotonic() < end:
            if keep_alive:
                self.send(**kw)
            self.spin(0.05)
        assert len(self.diags) > n
        st_ = self.diags[-1]
        return st_, {kv.key: kv.value for kv in st_.values}

    def close(self):
        self.ex.shutdown()
        self.node.destroy_node()
        self.probe.destroy_node()


@pytest.fixture
def rig(ros_context):
    made = []

    def make(**params):
        r = Rig(ros_context, **params)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def assert_safe(a):
    assert np.all(np.isfinite(a))
    assert R.v_min_mps - 1e-9 <= a[0] <= R.v_max_mps + 1e-9 and abs(a[1]) <= R.omega_max_radps + 1e-9


# ----------------------------------------------------------------------------- the healthy loop

def test_one_command_per_tick_equal_to_the_core_shield_with_plan_and_markers(rig, reference):
    want = reference([0.45, 0.2], np.array(W, dtype=np.float32))
    # the task command stops at the end: a stall on a loaded machine must not let the watchdog's
    # deceleration (after velocity_timeout_s) into the count before that
    r = rig(mode="dynamic", velocity_timeout_s=2.0)
    got = r.tick(task=(0.45, 0.2))
    np.testing.assert_allclose(got, want, atol=1e-6)
    r.run_healthy(8)  # 0.4 s+ of healthy loop: one command per tick, none from the watchdog
    r.spin(0.2)
    assert len(r.cmds) == 9 and r.node.layer.counts["watchdog_commands"] == 0
    r.send(task=None, weights=None)  # a scan alone does not tick
    r.spin(0.2)
    assert len(r.cmds) == 9
    assert r.spin_until(lambda: r.plans and r.markers, 2.0)
    assert r.plans[-1].header.frame_id == "base_link" and len(r.plans[-1].poses) == CFG.shield.horizon + 1
    assert len(r.markers[-1].markers[0].points) == CFG.lidar.n_sectors
    _, values = r.diag_values()
    for key in ("solve_ms_median", "solve_ms_p99", "fallbacks_total", "in_node_ms_p99", "overhead_ms_p99",
                "age_scan_s", "age_odom_s", "age_task_s", "age_weights_s", "mode", "fallback_weights_missing"):
        assert key in values, key
    assert values["mode"] == "dynamic" and float(values["solve_ms_median"]) > 0
    # which solver runs (the compiled one wherever a C compiler is found)
    assert values["backend_primary"] in ("compiled-c", "sx-vm") and values["backend_tuned"] in ("compiled-c", "ipopt")


def test_the_obstacles_are_where_the_lidar_mount_puts_them_in_base_link(rig):
    """A lidar 0.3 m ahead of base_link, turned half round: a return 1 m along its 0° ray (backwards
    on the robot) is an obstacle 0.7 m behind the robot's centre."""
    r = rig(mode="passthrough", lidar_yaw_offset_rad=math.pi, lidar_offset_xy_m=[0.3, 0.0])
    ranges = np.full(CFG.lidar.n_beams, np.inf)
    ranges[CFG.lidar.n_beams // 2] = 1.0  # the simulated lidar's beam at 0°
    a = r.tick(ranges=ranges, task=(0.2, 0.0))
    assert a is not None
    assert r.spin_until(lambda: r.markers, 2.0)
    pts = [(p.x, p.y) for p in r.markers[-1].markers[0].points]
    nearest = min(pts, key=lambda q: math.hypot(*q))
    assert nearest[0] == pytest.approx(-0.7, abs=0.02) and abs(nearest[1]) < 0.03


def test_stamped_output_and_invalid_parameters(rig, ros_context):
    from geometry_msgs.msg import TwistStamped

    r = rig(mode="passthrough", cmd_vel_stamped=True)
    r.send(task=(0.9, 0.0))
    assert r.spin_until(lambda: r.raw_cmds, 3.0)
    got = r.raw_cmds
    assert isinstance(got[0], TwistStamped) and got[0].header.frame_id == "base_link" and got[0].twist.linear.x == pytest.approx(R.v_max_mps)
    assert convert.stamp_to_ns(got[0].header.stamp) != r.k * 200_000_000  # the node's clock, not the scan's
    for bad, word in (({"mode": "fast"}, "mode"), ({"scan_timeout_s": -1.0}, "scan_timeout_s"),
                      ({"cmd_vel_stamp": "later"}, "cmd_vel_stamp"),
                      ({"weights_fallback": "none"}, "weights_fallback"),
                      ({"lidar_offset_xy_m": [0.1]}, "lidar_offset_xy_m"),
                      ({"lidar_offset_xy_m": [0.1, 5.0]}, "lidar_offset_xy_m")):
        with pytest.raises(ValueError, match=word):
            ShieldNode(context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in bad.items()])


def test_stamped_with_the_scan_a_tick_answers_and_a_watchdog_stop_with_the_clock(rig):
    # a loaded machine may deliver a scan well after the task command sent with it: pair them anyway
    r = rig(mode="passthrough", cmd_vel_stamped=True, cmd_vel_stamp="scan", pair_window_s=1.0,
            velocity_timeout_s=2.0, **{"frames.scan": "laser"})
    # what the node publishes, as it publishes it: /cmd_vel keeps only the latest message (depth 1),
    # so on a loaded machine a watchdog's stop right after a tick's command may replace it unseen
    sent, publish = [], r.node.pub_cmd.publish
    r.node.pub_cmd.publish = lambda m: (sent.append(m), publish(m))
    wall = lambda m: convert.stamp_to_ns(m.header.stamp) > 10**18  # noqa: E731 — the node's (wall) clock
    for malformed in (False, False, True, False):  # a malformed scan's tick answers it with a stop
        want = (r.k + 1) * 200_000_000  # the stamp send() gives the next scan
        msg = convert.make_scan_msg(ring_ranges(), convert.ns_to_stamp(want), "laser", CFG)
        if malformed:
            msg.angle_increment = 0.0
        n = len(sent)
        r.send(task=(0.3, 0.0), scan_msg=msg)
        assert r.spin_until(lambda: any(convert.stamp_to_ns(m.header.stamp) == want for m in sent[n:]), 5.0), \
            (malformed, want, [convert.stamp_to_ns(m.header.stamp) for m in sent][:4])
        # a watchdog command may come in between (the malformed scan), never one stamped with another scan
        assert all(wall(m) or convert.stamp_to_ns(m.header.stamp) == want for m in sent[n:])
    ticks = [m for m in sent if not wall(m)]
    assert [m.twist.linear.x > 0 for m in ticks[-2:]] == [False, True]  # the stop, then driving again
    assert r.spin_until(lambda: r.raw_cmds, 3.0) and isinstance(r.raw_cmds[0], type(sent[0]))  # and it goes out
    n = len(sent)
    assert r.spin_until(lambda: any(wall(m) for m in sent[n:]), 3.0)  # inputs stop: the watchdog stops


def test_main_help_and_bad_parameter_exit_codes(capsys):
    assert shield_node.main(["shield_node", "--help"]) == 0
    assert "fail" in capsys.readouterr().out
    assert shield_node.main(["shield_node", "--ros-args", "-p", "mode:=bogus"]) == 2
    assert "mode" in capsys.readouterr().err


# ----------------------------------------------------------------------------- fault injection

@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_nan_and_inf_scans_are_adapted_not_fatal(rig, value):
    r = rig(mode="dynamic") if math.isnan(value) else rig(mode="tuned")
    ranges = ring_ranges()
    ranges[::3] = value
    a = r.tick(ranges=ranges)
    assert a is not None
    assert_safe(a)


@pytest.mark.parametrize("kind", ["no_ranges", "zero_increment", "inverted_limits", "other_frame", "truncated",
                                  "narrow", "range_min_beyond_edge"])
def test_malformed_scan_stops_with_an_error_naming_the_scan(rig, kind):
    r = rig(mode="passthrough", **{"frames.scan": "laser"})  # the rig's scans are in laser
    r.run_healthy(2, task=(0.4, 0.0))
    msg = convert.make_scan_msg(ring_ranges(), convert.ns_to_stamp(10**9), "laser", CFG)
    if kind == "other_frame":  # e.g. a second scanner's topic: the yaw offset is not its mounting
        msg.header.frame_id = "camera_depth_frame"
    elif kind == "no_ranges":
        msg.ranges = []
    elif kind == "zero_increment":
        msg.angle_increment = 0.0
    elif kind == "truncated":  # a driver's message cut short: the missing directions must not read as free
        msg.ranges = msg.ranges[:40]
    elif kind == "narrow":  # every beam crowded into one direction
        msg.angle_increment, msg.angle_max = 1e-6, msg.angle_min + (len(msg.ranges) - 1) * 1e-6
    elif kind == "range_min_beyond_edge":  # returns within 1 m dropped as too near
        msg.range_min = 1.0
    else:  # every return would read as free space
        msg.range_min, msg.range_max = 10.0, 5.0
    t0 = time.monotonic()
    a = r.tick(scan_msg=msg, task=(0.4, 0.0))
    assert a is not None and np.all(a == 0)
    assert r.cmds[-1][0] - t0 < PERIOD
    status, values = r.diag_values()
    # ≥ 1: the watchdog may already have repeated the stop for the still-invalid source
    assert status.level == diagnostics.ERROR and "scan" in status.message and int(values["fallback_scan_invalid"]) >= 1
    if kind == "other_frame":
        assert "frame_id 'camera_depth_frame': expected 'laser'" in status.message


def test_a_scan_stamped_long_before_the_clock_stops_the_robot(rig):
    """scan_stamp_max_age_s (the real-robot profile sets it): a frozen lidar driver republishing its
    last scan arrives fresh but keeps its stamp."""
    r = rig(mode="passthrough", scan_stamp_max_age_s=0.5)
    scan_at = lambda age_s: convert.make_scan_msg(  # noqa: E731
        ring_ranges(), convert.ns_to_stamp(r.node.get_clock().now().nanoseconds - int(age_s * 1e9)), "laser", CFG)
    for _ in range(2):
        a = r.tick(scan_msg=scan_at(0.05), task=(0.4, 0.0))
        assert a is not None and a[0] == pytest.approx(0.4)
    a = r.tick(scan_msg=scan_at(3.0), task=(0.4, 0.0))
    assert a is not None and np.all(a == 0)
    status, _ = r.diag_values(scan_msg=scan_at(3.0), task=(0.4, 0.0))
    assert status.level == diagnostics.ERROR and "behind the node's clock" in status.message


def test_stale_odom_stops_within_one_control_period(rig):
    r = rig(mode="passthrough", odom_timeout_s=0.3)
    r.run_healthy(3)
    t_last_odom = time.monotonic()
    r.send(odom=False)  # the tracker died; scan and task keep coming
    r.spin(0.15)
    while time.monotonic() < t_last_odom + 0.6:
        r.send(odom=False)
        r.spin(0.05)
    hit = r.first_cmd_after(t_last_odom + 0.3)
    assert hit is not None and np.all(hit[1] == 0)
    assert hit[0] - (t_last_odom + 0.3) <= PERIOD
    assert all(np.all(a == 0) for t, a in r.cmds if t >= hit[0])
    status, values = r.diag_values(odom=False)
    assert status.level == diagnostics.ERROR and "odom" in status.message and values["source_odom"] == "odom_stale"


@pytest.mark.parametrize("field", ["twist.linear.x", "orientation.x", "orientation"])
def test_non_finite_odometry_stops_the_robot_naming_the_value(rig, field):
    """A non-finite component, or an orientation that is no unit quaternion (all zero, as an unset
    one: it would read as yaw 0), stops the robot naming the values."""
    r = rig(mode="passthrough")
    r.run_healthy(3)
    msg = convert.make_odom_msg(np.zeros(3), np.zeros(2), convert.ns_to_stamp(0))
    if field == "orientation":
        o = msg.pose.pose.orientation
        o.x = o.y = o.z = o.w = 0.0
        expected = "odometry orientation (x, y, z, w) = (0.0, 0.0, 0.0, 0.0) has norm 0: expected a unit quaternion"
    else:
        part, name = {"twist.linear.x": (msg.twist.twist.linear, "x"),
                      "orientation.x": (msg.pose.pose.orientation, "x")}[field]
        setattr(part, name, math.nan)
        expected = f"odometry {field}=nan: expected finite values"
    odom = r.node.layer.sources["odom"]
    r.pub["odom"].publish(msg)
    assert r.spin_until(lambda: odom.problem != "", 2.0)
    a = r.tick(odom=False)
    assert a is not None and np.all(a == 0)
    status, _ = r.diag_values(odom=False)
    assert status.level == diagnostics.ERROR and expected in status.message, status.message
    # a finite message again: the loop resumes. It goes first, as the bad one did (a tick's scan may be
    # taken before its odometry), and a watchdog stop sent just before it may still be on its way
    r.pub["odom"].publish(convert.make_odom_msg(np.zeros(3), np.zeros(2), convert.ns_to_stamp(0)))
    assert r.spin_until(lambda: odom.problem == "", 2.0)
    n = len(r.cmds)
    r.send()
    assert r.spin_until(lambda: any(a[0] > 0 for _, a in r.cmds[n:]), 2.0), r.cmds[n:]


def test_scan_that_stops_arriving_stops_the_robot_then_goes_quiet(rig):
    r = rig(mode="passthrough", scan_timeout_s=0.3, stop_publish_duration_s=0.5)
    r.run_healthy(3)
    t_last = r.cmds[-1][0]
    end = time.monotonic() + 1.4
    while time.monotonic() < end:  # odom and task continue, the lidar is dead
        r.send(scan=False)
        r.spin(0.05)
    after = [(t, a) for t, a in r.cmds if t > t_last]
    assert after and all(np.all(a == 0) for _, a in after)
    assert after[0][0] - (t_last + 0.3) <= PERIOD
    assert after[-1][0] - after[0][0] <= 0.5 + PERIOD  # bounded, then silent
    status, _ = r.diag_values(scan=False)
    assert status.level == diagnostics.ERROR and "scan" in status.message


def test_no_task_command_publishes_nothing_and_a_dead_task_agent_decelerates(rig):
    r = rig(mode="passthrough", velocity_timeout_s=0.3, decel_v_mps2=1.0, decel_omega_radps2=2.0,
            stop_publish_duration_s=0.3)
    for _ in range(6):  # sensors alive, no task command ever: nothing moves the robot
        r.send(task=None)
        r.spin(0.05)
    assert r.cmds == []
    # the ramp as the node publishes it: the probe's /cmd_vel keeps only the latest message (depth 1)
    sent, publish = [], r.node.pub_cmd.publish
    r.node.pub_cmd.publish = lambda m: (sent.append((time.monotonic(), convert.twist_to_vel(m))), publish(m))
    r.run_healthy(3, task=(0.5, 1.0))
    t_last_task = time.monotonic()
    end = t_last_task + 1.6
    while time.monotonic() < end:
        r.send(task=None)
        r.spin(0.05)
    ramp = [(t, a) for t, a in sent if t > t_last_task]
    assert ramp[0][0] - (t_last_task + 0.3) <= PERIOD
    prev = np.array([0.5, 1.0])
    for _, a in ramp:  # monotone toward zero (the watchdog's own period may stretch under load)
        assert np.all(np.abs(a) <= np.abs(prev) + 1e-9)
        prev = a
    assert np.allclose(ramp[-1][1], 0)
    zero_t = next(t for t, a in ramp if np.allclose(a, 0))
    assert zero_t - ramp[0][0] >= 0.5 - 0.06  # 1.0 rad/s at 2 rad/s² takes 0.5 s: no jump to zero
    _, values = r.diag_values(keep_alive=False)
    assert int(values["fallback_task_timeout"]) >= len(ramp)


def wall_ranges(wall_x_m: float, pose) -> np.ndarray:
    """The simulated lidar's ranges (beam i at −π + i·2π/N) of a wall x = wall_x_m seen from pose (x, y, θ)."""
    ang = pose[2] + (-math.pi + np.arange(CFG.lidar.n_beams) * 2 * math.pi / CFG.lidar.n_beams)
    c = np.cos(ang)
    with np.errstate(divide="ignore"):
        r = np.where(c > 1e-9, (wall_x_m - pose[0]) / c, np.inf)
    return np.minimum(r, CFG.lidar.range_max_m + 1.0)


def test_weights_at_every_corner_of_the_range_never_drive_into_a_wall_13_cm_ahead(rig):
    """Through the node: the robot 0.13 m from a wall, the task agent asking for full speed ahead,
    the supervisor's weights at each of the 2^(2+M) corners of its range. The robot follows each
    command (the shield's own Euler model) for 5 ticks; the footprint never reaches the wall, and
    every published plan keeps out of the obstacle points it was made for."""
    from dynshield_ros.core import spaces

    r = rig(mode="dynamic")
    wall = R.radius_m + 0.13
    worst = math.inf
    for c in itertools.product((-1.0, 1.0), repeat=2 + CFG.lidar.n_sectors):
        w = spaces.supervisor_action_to_weights(np.array(c), CFG)
        r.pub["events"].publish(convert.event_msg("reset", sim_time_s=float(r.k)))
        pose = np.zeros(3)
        for _ in range(5):
            n_plans, n_markers = len(r.plans), len(r.markers)
            a = r.tick(ranges=wall_ranges(wall, pose), task=(R.v_max_mps, 0.0), weights=w.astype(np.float32))
            assert a is not None, f"no command for weights {w.round(3).tolist()}"
            assert_safe(a)
            pose = pose + R.dt_s * np.array([a[0] * math.cos(pose[2]), a[0] * math.sin(pose[2]), a[1]])
            gap = wall - pose[0] - R.radius_m
            worst = min(worst, gap)
            assert gap > 0, f"weights {w.round(3).tolist()}: command {a} reached the wall (gap {gap:.3f} m)"
            # the tick's plan keeps out of the tick's obstacle points (both in base_link of that tick)
            assert r.spin_until(lambda: len(r.plans) > n_plans and len(r.markers) > n_markers, 1.0)
            plan = np.array([(q.pose.position.x, q.pose.position.y) for q in r.plans[-1].poses])
            pts = np.array([(q.x, q.y) for q in r.markers[-1].markers[0].points])
            plan_gap = np.min(np.linalg.norm(plan[:, None, :] - pts[None], axis=-1)) - R.radius_m
            assert plan_gap > 0, f"weights {w.round(3).tolist()}: the published plan meets an obstacle point"
    assert worst > 0


@pytest.mark.parametrize("weights, reason", [([1.0, 1.0, 0.3], "weights_wrong_length"),
                                             ([1.0, math.nan, 0.3, 0.3, 0.3, 0.3], "weights_nonfinite"),
                                             ([1.0, 1.0, -0.3, 0.3, 0.3, 0.3], "weights_negative")])
def test_garbage_weights_take_the_configured_fallback_in_the_same_tick(rig, reference, weights, reason):
    want = reference([0.45, 0.2], CFG.shield.default_weights)
    r = rig(mode="dynamic")
    t0 = time.monotonic()
    a = r.tick(weights=weights, task=(0.45, 0.2))
    assert a is not None and r.cmds[0][0] - t0 <= PERIOD
    np.testing.assert_allclose(a, want, atol=1e-6)
    status, values = r.diag_values()
    assert status.level == diagnostics.WARN and int(values[f"fallback_{reason}"]) == 1 and "default weights" in status.message


def test_weights_that_stop_arriving_fall_back_to_tuned_within_one_period(rig):
    r = rig(mode="dynamic", weights_fallback="tuned")
    r.run_healthy(2)
    t0 = time.monotonic()
    a = r.tick(weights=None, timeout_s=1.0)  # the supervisor died
    assert a is not None
    assert_safe(a)
    assert r.cmds[-1][0] - t0 <= PERIOD
    lay = r.node.layer
    assert lay.last_reasons[0] == "weights_missing"
    # the tuned shield, unless its own solve ran over shield.time_budget_s (IPOPT on a loaded machine): stop
    assert lay.last_decision == "tuned" or (lay.last_decision == "stop" and "solver_over_budget" in lay.last_reasons)


def test_task_command_nan_is_treated_as_zero_and_events_reset_the_shield(rig):
    r = rig(mode="dynamic")
    a = r.tick(task=(math.nan, math.inf))
    assert a is not None
    assert_safe(a)
    _, values = r.diag_values()
    assert int(values["fallback_task_nonfinite"]) == 1
    r.pub["events"].publish(convert.event_msg("reset", sim_time_s=1.0))
    assert r.spin_until(lambda: r.node.layer.counts["resets"] == 1, 2.0)


def test_a_task_command_far_beyond_the_bounds_is_clipped_and_warned_on_diagnostics(rig):
    r = rig(mode="passthrough")
    r.run_healthy(2)
    a = r.tick(task=(1e9, 0.0))
    assert a is not None and a[0] == pytest.approx(R.v_max_mps)
    st_, values = r.diag_values(task=(1e9, 0.0))
    assert st_.level == diagnostics.WARN and "v=1e+09 m/s" in st_.message, st_.message
    assert int(values["fallback_task_out_of_bounds"]) >= 1


# ----------------------------------------------------------------------------- fuzzing

class _Recorder:
    def __init__(self):
        self.msgs = []

    def publish(self, msg):
        self.msgs.append(msg)


f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
f64 = st.floats(allow_nan=True, allow_infinity=True)


@pytest.fixture(scope="module")
def fuzz_node():
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=unique_domain_id())
    node = ShieldNode(context=ctx, parameter_overrides=[Parameter("mode", value="dynamic")])
    node.pub_cmd = _Recorder()
    yield node
    node.destroy_node()
    ctx.try_shutdown()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(ranges=st.lists(f32, max_size=300), angle_min=f32, angle_inc=f32, range_min=f32, range_max=f32,
       v=f64, w=f64, weights=st.lists(f32, max_size=9), odom_x=f64, watchdog_after=st.floats(0.0, 1.0))
def test_fuzzed_messages_never_crash_and_never_give_an_unsafe_command(fuzz_node, ranges, angle_min, angle_inc,
                                                                     range_min, range_max, v, w, weights, odom_x,
                                                                     watchdog_after):
    node = fuzz_node
    rec = node.pub_cmd
    n0 = len(rec.msgs)
    scan = LaserScan()
    scan.angle_min, scan.angle_increment, scan.range_min, scan.range_max = angle_min, angle_inc, range_min, range_max
    with np.errstate(all="ignore"):  # consistent where float32 holds it, so the adapter is fuzzed too
        scan.angle_max = float(np.float32(angle_min + max(len(ranges) - 1, 0) * float(np.float32(angle_inc))))
    scan.ranges = ranges
    odom = Odometry()
    odom.pose.pose.position.x = odom_x
    twist = Twist()
    twist.linear.x, twist.angular.z = v, w
    node._on_odom(odom)
    node._on_scan(scan)
    node._on_task(twist)
    node._on_weights(Float32MultiArray(data=weights))
    node.layer.last_watchdog = None
    node.layer.sources["scan"].t -= watchdog_after  # as if time had passed
    node._on_watchdog()
    node._on_event(String(data=json.dumps({"event": "collision", "sim_time_s": 1e6 + watchdog_after})))
    node._on_event(String(data="{not json"))
    node._publish_diagnostics()
    assert len(rec.msgs) - n0 >= 1  # one tick per complete input set (plus watchdog commands)
    for m in rec.msgs[n0:]:
        assert_safe(convert.twist_to_vel(m))


# ----------------------------------------------------------------------------- latency

def test_measure_node_latency_reports_in_node_time():
    out = shield_node.measure_node_latency(n=40, mode="dynamic", domain_id=unique_domain_id())
    assert out["n"] == 40
    for k in ("in_node_ms_median", "in_node_ms_p99", "solve_ms_p99", "overhead_ms_p99", "round_trip_ms_p99"):
        assert math.isfinite(out[k]) and out[k] > 0, k
    assert out["overhead_ms_median"] < out["in_node_ms_median"]


@pytest.mark.parametrize("data", ["[" * 100_000, "not json", "[1, 2]", '{"event": {"a": 1}}'])
def test_events_that_are_not_episode_events_are_ignored(fuzz_node, data):
    resets = fuzz_node.layer.counts["resets"]
    fuzz_node._on_event(String(data=data))  # would raise out of the callback and end the node
    assert fuzz_node.layer.counts["resets"] == resets


def test_a_reset_with_a_time_that_is_no_float_still_resets(fuzz_node):
    resets = fuzz_node.layer.counts["resets"]
    fuzz_node._on_event(String(data='{"event": "reset", "sim_time_s": 1' + "0" * 400 + "}"))  # float() overflows
    assert fuzz_node.layer.counts["resets"] == resets + 1


def test_with_check_scan_returns_the_node_does_not_step_into_a_return_its_sector_point_hides(rig):
    """One sector, two returns: A (0.25 m at 79°) is the sector's point, B (0.30 m at 7°) is
    farther now but within the footprint after one step at full speed. As config/rosbot_xl.yaml
    runs it (shield.check_scan_returns), the node's command keeps out of B and /diagnostics
    names the refusal; with the comparison's defaults the same tick drives into B."""
    n = CFG.lidar.n_beams
    ranges = np.full(n, np.inf)
    ranges[n // 2 + 2], ranges[n // 2 + 22] = 0.30, 0.25  # beams at 7.2° and 79.2°
    ang = -math.pi + (n // 2 + 2) * 2 * math.pi / n
    B = 0.30 * np.array([math.cos(ang), math.sin(ang)])
    s = CFG.shield
    w = [s.r0_max, s.r0_max, s.w_min, s.w_min, s.w_min, s.w_min]

    def one_step_gap(a):
        return float(np.hypot(*(np.array([a[0] * R.dt_s, 0.0]) - B))) - R.radius_m

    blind = rig(mode="dynamic").tick(ranges=ranges, task=(R.v_max_mps, 0.0), weights=w)
    assert blind is not None and one_step_gap(blind) <= 0  # the scene: without the check, contact
    r = rig(mode="dynamic", **{"shield.check_scan_returns": True})
    a = r.tick(ranges=ranges, task=(R.v_max_mps, 0.0), weights=w)
    assert a is not None and one_step_gap(a) > 0
    _, values = r.diag_values(ranges=ranges, task=(R.v_max_mps, 0.0), weights=w)
    assert int(values["fallback_plan_contact"]) >= 1
