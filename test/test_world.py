"""The PyBullet world: layouts, determinism, kinematics, lidar, events."""
import math
import re

import numpy as np
import pytest

from dynshield_ros.core.config import default_config, from_dict, load_config
from dynshield_ros.core.world import LAYOUTS, World


@pytest.fixture(params=sorted(LAYOUTS))
def world(request):
    w = World(default_config(request.param))
    yield w
    w.close()


def test_layout_counts_and_no_overlap(world):
    n_pillars, n_walls = LAYOUTS[world.cfg.world.env]
    for seed in range(5):
        r = world.reset(seed)
        assert len(world.circles) == n_pillars
        assert len(world.boxes) == 4 + 2 * n_walls
        clearance = world.cfg.robot.radius_m + world.cfg.world.clearance_m
        assert world.free_distance(*r.pose[:2]) >= clearance
        assert world.free_distance(*r.goal) >= clearance
        assert math.dist(r.pose[:2], r.goal) >= world.cfg.world.min_goal_distance_m


def test_deterministic_per_seed(world):
    a = world.reset(7)
    obs_a = world.obstacles()
    steps_a = [world.step(0.3, 0.2).ranges for _ in range(5)]
    b = world.reset(7)
    assert world.obstacles() == obs_a
    np.testing.assert_array_equal(a.pose, b.pose)
    for ra in steps_a:
        np.testing.assert_array_equal(ra, world.step(0.3, 0.2).ranges)
    world.reset(8)
    assert world.obstacles() != obs_a


def test_unicycle_kinematics_and_clipping():
    cfg = from_dict({"world": {"env": "env1"}}, default_config())
    w = World(cfg)
    w.reset(0)
    w.circles = np.zeros((0, 3))  # empty arena so nothing interferes
    w._box_array = w._box_array[:4]
    w.pose = np.array([0.0, 0.0, 0.0])
    r = w.step(0.3, 0.0)
    np.testing.assert_allclose(r.pose, [0.06, 0.0, 0.0], atol=1e-12)
    r = w.step(5.0, 9.0)  # clipped to v_max, omega_max
    np.testing.assert_allclose(r.velocity, [cfg.robot.v_max_mps, cfg.robot.omega_max_radps])
    r = w.step(float("nan"), float("inf"))
    np.testing.assert_array_equal(r.velocity, [0.0, 0.0])
    w.close()


def test_lidar_sees_a_pillar_at_the_right_range():
    w = World(default_config("env1"))
    w.reset(0)
    w.pose = np.array([0.0, 0.0, math.pi / 2])
    w.circles = np.array([[2.0, 0.0, 0.3]])  # analytic copy for collisions
    w._box_array = w._box_array[:4]
    w._build_bodies()
    ranges = w.lidar()
    # robot heading +y, pillar at +x = bearing −90° = beam 25 of 100 (−π + 25·2π/100)
    assert int(np.nanargmin(ranges)) == 25
    assert ranges[25] == pytest.approx(1.7, abs=1e-3)
    w.close()


def test_a_mounted_lidar_sees_from_its_place_and_yaw():
    """World.lidar(mount): a lidar turned by π sees the centre lidar's scan half a turn on (its beam
    i is the centre's beam i + N/2), and one 0.1 m ahead sees a pillar ahead 0.1 m nearer."""
    w = World(default_config("env1"))
    w.reset(0)
    w.pose = np.array([0.0, 0.0, 0.0])
    w.circles = np.array([[2.0, 0.0, 0.3]])
    w._box_array = w._box_array[:4]
    w._build_bodies()
    centre = w.lidar()
    assert np.allclose(w.lidar((0.0, 0.0, math.pi)), np.roll(centre, -50), atol=1e-5, equal_nan=True)
    ahead = w.lidar((0.1, 0.0, 0.0))
    assert ahead[50] == pytest.approx(centre[50] - 0.1, abs=1e-3)  # beam 50 points ahead (0 rad)
    assert np.array_equal(w.lidar((0.0, 0.0, 0.0)), centre)  # the default is the training lidar, bit for bit
    w.close()


def test_collision_goal_and_stuck_events():
    w = World(default_config("env1"))
    w.reset(1)
    # drive straight into a pillar
    px, py, pr = w.circles[0]
    w.pose = np.array([px - pr - 0.5, py, 0.0])
    events = []
    for _ in range(40):
        r = w.step(0.5, 0.0)
        events += r.events
        if r.terminated:
            break
    assert "collision" in events and r.terminated and not r.truncated
    # reach a goal: place it just ahead
    w.reset(2)
    w.pose = np.array([*w.goal, 0.0]) - np.array([0.25, 0.0, 0.0])
    old_goal = w.goal.copy()
    r = w.step(0.0, 0.0)
    assert "goal_reached" in r.events and not np.allclose(r.goal, old_goal)
    # standing still ends the episode as stuck after stuck_steps
    w.reset(3)
    for i in range(w.cfg.world.stuck_steps):
        r = w.step(0.0, 0.5)
    assert "stuck" in r.events and r.terminated


def test_time_limit_truncates():
    cfg = from_dict({"world": {"max_steps": 3, "env": "env1"}})
    w = World(cfg)
    w.reset(0)
    rs = [w.step(0.0, 0.0) for _ in range(3)]
    assert rs[-1].truncated and not rs[-1].terminated and "time_limit" in rs[-1].events
    w.close()


def test_unknown_env_is_a_clear_error():
    with pytest.raises(ValueError, match="env4"):
        from_dict({"world": {"env": "env4"}})


@pytest.mark.parametrize("section, key, value, message", [
    ("world", "clearance_m", -1.0, "world.clearance_m=-1.0: expected >= 0"),
    ("world", "pillar_radius_m", [0.4, 0.2], "world.pillar_radius_m=[0.4, 0.2]: expected 0 < min <= max"),
    ("world", "goal_tolerance_m", 0.0, "world.goal_tolerance_m=0.0: expected > 0"),
    ("lidar", "height_m", 0.0, "lidar.height_m=0.0: expected > 0"),
    ("shield", "horizon", 10**7, "shield.horizon=10000000: expected 2 to 100"),  # would never finish building
])
def test_world_geometry_is_range_checked(section, key, value, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        from_dict({section: {key: value}})


def test_a_config_file_that_is_not_a_mapping_of_yaml_names_the_file(tmp_path):
    bad, listed = tmp_path / "bad.yaml", tmp_path / "list.yaml"
    bad.write_text("world: {env: [\n")
    listed.write_text("- world\n")
    with pytest.raises(ValueError, match=r"bad.yaml: not valid YAML"):
        load_config(str(bad))
    with pytest.raises(ValueError, match=r"list.yaml: expected a mapping at top level, got list"):
        load_config(str(listed))
