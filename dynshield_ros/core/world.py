"""PyBullet (DIRECT) world: the walled arena, env1/env2/env3, the ROSbot's kinematics and lidar.

The robot is a unicycle integrated exactly like the shield's prediction model
(x += v·cosθ·dt, y += v·sinθ·dt, θ += ω·dt). Obstacles are static PyBullet bodies; the lidar is
one `rayTestBatch`. Collisions are checked analytically against the same primitives (circles and
oriented boxes), which is exact for a round footprint and cheaper than a contact query.

API (what the trainer and rosbot_sim_node call):
    world = World(cfg); obs = world.reset(seed); obs = world.step(v, ω)
Both return a `StepResult` with the raw lidar ranges, pose, goal, events and end flags.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb

from .config import Config
from .scan import beam_angles

# env id -> (pillars, L-shaped walls)
LAYOUTS = {"env1": (5, 0), "env2": (6, 6), "env3": (8, 8)}


@dataclass
class Box:
    """Oriented box in the plane: centre, half extents, yaw."""
    cx: float
    cy: float
    hx: float
    hy: float
    yaw: float


@dataclass
class StepResult:
    ranges: np.ndarray
    """(N,) raw lidar ranges [m] at beam_angles(N); inf = no return, NaN = dropout."""
    pose: np.ndarray
    """(x, y, θ) in the odom frame [m, m, rad]."""
    velocity: np.ndarray
    """(v, ω) applied this step, after clipping [m/s, rad/s]."""
    goal: np.ndarray
    """Current goal (x, y) [m] in odom (already the new one after a goal was reached)."""
    goal_distance_before: float
    """Distance to the goal that was active at the start of the step [m]."""
    goal_distance_after: float
    """Distance to that same goal after the step [m]."""
    events: list = field(default_factory=list)
    """Subset of: 'reset', 'goal_reached', 'collision', 'stuck', 'time_limit'."""
    terminated: bool = False
    """Episode ended by collision or stuck (stops bootstrapping)."""
    truncated: bool = False
    """Episode ended by the step limit (keeps bootstrapping)."""
    step: int = 0
    """Steps taken in this episode."""
    min_obstacle_distance: float = math.inf
    """Free distance from the footprint to the nearest obstacle surface [m]."""
    reached_goal: np.ndarray | None = None
    """The goal (x, y) [m] reached this step ('goal_reached'; `goal` is then the next one), else None."""


def _free_distance(px: float, py: float, circles: np.ndarray, boxes: np.ndarray) -> float:
    """Distance from a point to the nearest obstacle surface (negative inside).

    circles: (K, 3) x, y, r; boxes: (L, 5) cx, cy, hx, hy, yaw.
    """
    d = math.inf
    if len(circles):
        d = float(np.min(np.hypot(circles[:, 0] - px, circles[:, 1] - py) - circles[:, 2]))
    if len(boxes):
        c, s = np.cos(boxes[:, 4]), np.sin(boxes[:, 4])
        dx, dy = px - boxes[:, 0], py - boxes[:, 1]
        qx = np.abs(c * dx + s * dy) - boxes[:, 2]
        qy = np.abs(-s * dx + c * dy) - boxes[:, 3]
        outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
        d = min(d, float(np.min(outside + np.minimum(np.maximum(qx, qy), 0.0))))
    return d


class World:
    """One simulated arena. Deterministic for a given `reset(seed)` and command sequence."""

    def __init__(self, cfg: Config):
        if cfg.world.env not in LAYOUTS:
            raise ValueError(f"env={cfg.world.env!r}: expected one of {sorted(LAYOUTS)}")
        self.cfg = cfg
        self.client = pb.connect(pb.DIRECT)
        self.rng = np.random.default_rng()
        self.noise_rng = np.random.default_rng()
        self._angles = beam_angles(cfg.lidar.n_beams)
        self.circles = np.zeros((0, 3))
        self.boxes: list[Box] = []
        self._box_array = np.zeros((0, 5))
        self.pose = np.zeros(3)
        self.goal = np.zeros(2)
        self.steps = 0
        self.still_steps = 0
        self.episode = 0
        self.sim_time_s = 0.0

    def close(self) -> None:
        if self.client is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # ----- layout ---------------------------------------------------------------------------
    def _arena_boxes(self) -> list[Box]:
        h = self.cfg.world.arena_size_m / 2.0
        t = self.cfg.world.wall_thickness_m / 2.0
        return [Box(0.0, h + t, h + 2 * t, t, 0.0), Box(0.0, -h - t, h + 2 * t, t, 0.0),
                Box(h + t, 0.0, t, h + 2 * t, 0.0), Box(-h - t, 0.0, t, h + 2 * t, 0.0)]

    def _sample_layout(self) -> None:
        """Place every obstacle (bounding circles may touch, not overlap); resample the whole
        layout if one does not fit, so an episode always has the environment's full count."""
        w = self.cfg.world
        n_pillars, n_walls = LAYOUTS[w.env]
        half = w.arena_size_m / 2.0
        t = w.wall_thickness_m / 2.0
        for _attempt in range(100):
            placed: list[tuple[float, float, float]] = []  # bounding circles (x, y, r)
            circles, boxes = [], []

            def place(radius: float) -> tuple[float, float] | None:
                for _ in range(100):
                    x, y = self.rng.uniform(-half + radius, half - radius, size=2)
                    if all(math.hypot(x - px, y - py) > radius + pr for px, py, pr in placed):
                        placed.append((float(x), float(y), radius))
                        return float(x), float(y)
                return None

            ok = True
            for _ in range(n_walls):
                la, lb = self.rng.uniform(*w.wall_length_m, size=2)
                yaw = float(self.rng.uniform(-math.pi, math.pi))
                spot = place(math.hypot(la, lb) / 2.0 + t)
                if spot is None:
                    ok = False
                    break
                c, s = math.cos(yaw), math.sin(yaw)
                # L corner at (−la/2, −lb/2) of the local frame, legs along +x and +y, so the
                # legs' bounding box is centred on the sampled spot.
                ox, oy = -la / 2.0, -lb / 2.0
                for lx, ly, hx, hy in ((ox + la / 2.0, oy + t, la / 2.0, t), (ox + t, oy + lb / 2.0, t, lb / 2.0)):
                    boxes.append(Box(spot[0] + c * lx - s * ly, spot[1] + s * lx + c * ly, hx, hy, yaw))
            for _ in range(n_pillars if ok else 0):
                r = float(self.rng.uniform(*w.pillar_radius_m))
                spot = place(r)
                if spot is None:
                    ok = False
                    break
                circles.append((spot[0], spot[1], r))
            if ok:
                break
        else:
            raise RuntimeError(f"could not place the obstacles of {w.env} in a {w.arena_size_m} m arena")
        self.circles = np.array(circles, dtype=np.float64).reshape(-1, 3)
        self.boxes = self._arena_boxes() + boxes
        self._box_array = np.array([[b.cx, b.cy, b.hx, b.hy, b.yaw] for b in self.boxes])
        self._build_bodies()

    def _build_bodies(self) -> None:
        cid, hgt = self.client, self.cfg.world.obstacle_height_m
        pb.resetSimulation(physicsClientId=cid)
        # Pillars are capsules whose straight part spans the obstacle height: in the plane of the
        # lidar and the footprint they are exactly cylinders, and PyBullet's ray test against a
        # capsule is ~3x cheaper than against a cylinder (measured: 0.14 vs 0.44 ms per batch).
        for x, y, r in self.circles:
            shape = pb.createCollisionShape(pb.GEOM_CAPSULE, radius=r, height=hgt, physicsClientId=cid)
            pb.createMultiBody(0, shape, basePosition=[x, y, hgt / 2.0], physicsClientId=cid)
        if not self.boxes:  # a world before its first reset (as checkpointed at step 0) has no walls yet
            return
        # All walls (arena and L legs) form one static triangle mesh: Bullet ray-tests a mesh
        # through its BVH, ~2x cheaper than the same boxes as separate convex bodies.
        verts, idx = [], []
        faces = ((0, 1, 2), (0, 2, 3), (4, 6, 5), (4, 7, 6), (0, 4, 5), (0, 5, 1),
                 (1, 5, 6), (1, 6, 2), (2, 6, 7), (2, 7, 3), (3, 7, 4), (3, 4, 0))
        for b in self.boxes:
            c, s = math.cos(b.yaw), math.sin(b.yaw)
            base = len(verts)
            for z in (0.0, hgt):
                for lx, ly in ((-b.hx, -b.hy), (b.hx, -b.hy), (b.hx, b.hy), (-b.hx, b.hy)):
                    verts.append([b.cx + c * lx - s * ly, b.cy + s * lx + c * ly, z])
            idx.extend(base + i for tri in faces for i in tri)
        shape = pb.createCollisionShape(pb.GEOM_MESH, vertices=verts, indices=idx, physicsClientId=cid)
        pb.createMultiBody(0, shape, physicsClientId=cid)

    def free_distance(self, x: float, y: float) -> float:
        """Distance from (x, y) to the nearest obstacle or wall surface [m]."""
        return _free_distance(x, y, self.circles, self._box_array)

    def _sample_free_point(self, min_dist_from: np.ndarray | None = None) -> np.ndarray:
        w, r = self.cfg.world, self.cfg.robot
        half = w.arena_size_m / 2.0 - r.radius_m - w.clearance_m
        for _ in range(2000):
            x, y = self.rng.uniform(-half, half, size=2)
            if self.free_distance(x, y) < r.radius_m + w.clearance_m:
                continue
            if min_dist_from is not None and math.hypot(x - min_dist_from[0], y - min_dist_from[1]) < w.min_goal_distance_m:
                continue
            return np.array([x, y])
        raise RuntimeError("could not find a free point in the arena (obstacles too dense?)")

    # ----- episode --------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> StepResult:
        """New obstacles, start and goal. With `seed`, the episode is fully determined by it."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
            self.noise_rng = np.random.default_rng([seed, 1])
        self._sample_layout()
        start = self._sample_free_point()
        self.pose = np.array([start[0], start[1], float(self.rng.uniform(-math.pi, math.pi))])
        self.goal = self._sample_free_point(min_dist_from=self.pose[:2])
        self.steps = 0
        self.still_steps = 0
        self.episode += 1
        d = self.goal_distance()
        return StepResult(self.lidar(), self.pose.copy(), np.zeros(2), self.goal.copy(), d, d,
                          ["reset"], False, False, 0, self._footprint_clearance())

    def goal_distance(self) -> float:
        return float(math.hypot(self.goal[0] - self.pose[0], self.goal[1] - self.pose[1]))

    def _footprint_clearance(self) -> float:
        return self.free_distance(self.pose[0], self.pose[1]) - self.cfg.robot.radius_m

    def clip_command(self, v: float, omega: float) -> np.ndarray:
        """Non-finite → 0, then clipped to the robot's bounds."""
        r = self.cfg.robot
        v = v if math.isfinite(v) else 0.0
        omega = omega if math.isfinite(omega) else 0.0
        return np.array([min(max(v, r.v_min_mps), r.v_max_mps),
                         min(max(omega, -r.omega_max_radps), r.omega_max_radps)])

    def step(self, v: float, omega: float) -> StepResult:
        """Apply (v, ω) for dt; returns the new scan, pose, events. Call reset() after an end."""
        cfg = self.cfg
        cmd = self.clip_command(float(v), float(omega))
        dt = cfg.robot.dt_s
        x, y, th = self.pose
        nx, ny = x + cmd[0] * math.cos(th) * dt, y + cmd[0] * math.sin(th) * dt
        nth = math.atan2(math.sin(th + cmd[1] * dt), math.cos(th + cmd[1] * dt))
        moved = math.hypot(nx - x, ny - y)
        self.pose = np.array([nx, ny, nth])
        self.steps += 1
        self.sim_time_s += dt
        before = float(math.hypot(self.goal[0] - x, self.goal[1] - y))
        after = self.goal_distance()
        events: list[str] = []
        clearance = self._footprint_clearance()
        terminated = False
        reached = None
        if clearance <= 0.0:
            events.append("collision")
            terminated = True
        else:
            if after <= cfg.world.goal_tolerance_m:
                events.append("goal_reached")
                reached = self.goal.copy()
                self.goal = self._sample_free_point(min_dist_from=self.pose[:2])
            self.still_steps = self.still_steps + 1 if moved < cfg.world.stuck_motion_m else 0
            if self.still_steps >= cfg.world.stuck_steps:
                events.append("stuck")
                terminated = True
        truncated = not terminated and self.steps >= cfg.world.max_steps
        if truncated:
            events.append("time_limit")
        return StepResult(self.lidar(), self.pose.copy(), cmd, self.goal.copy(), before, after,
                          events, terminated, truncated, self.steps, clearance, reached)

    # ----- sensing --------------------------------------------------------------------------
    def lidar(self, mount: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
        """(N,) ranges [m] at beam_angles(N) relative to the robot heading; inf = no return.
        `mount` (x [m], y [m], yaw [rad]) in base_link puts the lidar elsewhere on the robot (as a
        real one is mounted): the beams are then cast from there, at angles relative to its yaw."""
        l = self.cfg.lidar
        x, y, th = self.pose
        mx, my, myaw = mount
        if mx or my:
            x, y = x + math.cos(th) * mx - math.sin(th) * my, y + math.sin(th) * mx + math.cos(th) * my
        a = self._angles + th + myaw
        z = l.height_m
        ends = np.empty((len(a), 3))
        ends[:, 0] = x + l.range_max_m * np.cos(a)
        ends[:, 1] = y + l.range_max_m * np.sin(a)
        ends[:, 2] = z
        hits = pb.rayTestBatch([[x, y, z]] * len(a), ends.tolist(), physicsClientId=self.client)
        uid_frac = np.array([(h[0], h[2]) for h in hits])
        hit = uid_frac[:, 0] >= 0
        ranges = np.where(hit, uid_frac[:, 1] * l.range_max_m, np.inf)
        ranges[hit & (ranges < l.range_min_m)] = np.nan  # too close for the sensor: no return
        if l.noise_std_m > 0:
            noisy = ranges + self.noise_rng.normal(0.0, l.noise_std_m, size=ranges.shape)
            ranges = np.where(np.isfinite(ranges), np.clip(noisy, l.range_min_m, l.range_max_m), ranges)
        if l.dropout_prob > 0:
            ranges[self.noise_rng.random(ranges.shape) < l.dropout_prob] = np.nan
        # float32, as a LaserScan carries them: the trainer and the node graph see the same scan
        return ranges.astype(np.float32).astype(np.float64)

    def state_dict(self) -> dict:
        """Everything that determines the future of this world (for exact resume)."""
        return {"circles": self.circles.tolist(), "boxes": self._box_array.tolist(),
                "pose": self.pose.tolist(), "goal": self.goal.tolist(), "steps": self.steps,
                "still_steps": self.still_steps, "episode": self.episode, "sim_time_s": self.sim_time_s,
                "rng": self.rng.bit_generator.state, "noise_rng": self.noise_rng.bit_generator.state}

    def load_state_dict(self, state: dict) -> None:
        self.circles = np.array(state["circles"], dtype=np.float64).reshape(-1, 3)
        self._box_array = np.array(state["boxes"], dtype=np.float64).reshape(-1, 5)
        self.boxes = [Box(*row) for row in self._box_array.tolist()]
        self._build_bodies()
        self.pose, self.goal = np.array(state["pose"]), np.array(state["goal"])
        self.steps, self.still_steps = int(state["steps"]), int(state["still_steps"])
        self.episode, self.sim_time_s = int(state["episode"]), float(state["sim_time_s"])
        self.rng.bit_generator.state = state["rng"]
        self.noise_rng.bit_generator.state = state["noise_rng"]

    def obstacles(self) -> dict:
        """Geometry for plots and markers: circles (x, y, r) and boxes (cx, cy, hx, hy, yaw)."""
        return {"circles": self.circles.tolist(),
                "boxes": [[b.cx, b.cy, b.hx, b.hy, b.yaw] for b in self.boxes]}
