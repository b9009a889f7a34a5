"""Scan adapter properties (DESIGN §4)."""
import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dynshield_ros.core.config import default_config
from dynshield_ros.core.scan import MIN_FIELD_OF_VIEW_RAD, adapt_scan, beam_angles, check_scan_geometry, sector_points

CFG = default_config()
N, RMAX = CFG.lidar.n_beams, CFG.lidar.range_max_m

raw_value = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32),
                      st.floats(min_value=-1.0, max_value=50.0))


@st.composite
def geometries(draw):
    n = draw(st.integers(1, 4000))
    inc_mag = draw(st.floats(1e-4, 2 * math.pi / max(n - 1, 1) + 1e-6))
    inc = inc_mag * draw(st.sampled_from([1.0, -1.0]))
    angle_min = draw(st.floats(-2 * math.pi, 2 * math.pi))
    yaw = draw(st.floats(-math.pi, math.pi))
    return n, angle_min, inc, yaw


@settings(max_examples=300, deadline=None)
@given(geometries(), st.data())
def test_output_always_100_finite_in_unit_interval(geom, data):
    n, angle_min, inc, yaw = geom
    ranges = data.draw(st.lists(raw_value, min_size=n, max_size=n)) if n <= 200 else \
        np.random.default_rng(n).choice([np.nan, np.inf, -np.inf, -1.0, 0.05, 3.0, 40.0], size=n)
    out = adapt_scan(ranges, angle_min, inc, 0.1, 40.0, CFG, yaw_offset_rad=yaw)
    assert out.shape == (N,)
    assert np.all(np.isfinite(out))
    assert np.all((out >= 0.0) & (out <= 1.0))


@settings(max_examples=300, deadline=None)
@given(st.integers(0, N - 1), st.floats(0.2, 4.9), st.integers(1, 4000), st.booleans(),
       st.floats(-math.pi, math.pi))
def test_single_obstacle_lands_in_right_beam_and_sector(beam, dist, n_raw, clockwise, yaw):
    """A lidar with any resolution and mounting yaw sees one return at the bearing of `beam`."""
    target = beam_angles(N)[beam]
    inc = (2 * math.pi / n_raw) * (-1.0 if clockwise else 1.0)
    laser_angles = np.arange(n_raw) * inc
    # the raw beam closest to the target bearing (in base_link) carries the return
    base_angles = laser_angles + yaw
    err = np.angle(np.exp(1j * (base_angles - target)))
    k = int(np.argmin(np.abs(err)))
    if abs(err[k]) > math.pi / N * 0.999:  # coarse lidar: no raw beam inside this bin
        return
    ranges = np.full(n_raw, np.inf)
    ranges[k] = dist
    out = adapt_scan(ranges, 0.0, inc, 0.1, 10.0, CFG, yaw_offset_rad=yaw)
    assert int(np.argmin(out)) == beam
    assert out[beam] == pytest.approx(dist / RMAX)
    pts = sector_points(out, CFG)
    sector = beam // (N // CFG.lidar.n_sectors)
    assert np.hypot(*pts[sector]) == pytest.approx(dist)
    bearing = math.atan2(pts[sector][1], pts[sector][0])
    assert abs(np.angle(np.exp(1j * (bearing - target)))) < 1e-9


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 719), st.floats(0.3, 4.0), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3),
       st.sampled_from([0.0, math.pi, math.pi / 2]))
def test_an_offset_lidar_reports_points_from_the_base_link_origin(k, r, tx, ty, yaw):
    """A lidar mounted at (tx, ty) in base_link: its return becomes the base_link point it hit, at
    that point's range and bearing from the robot's centre (as the simulated, centred lidar)."""
    n_raw, inc = 720, 2 * math.pi / 720
    ranges = np.full(n_raw, np.inf)
    ranges[k] = r
    a = -math.pi + k * inc + yaw
    px, py = tx + r * math.cos(a), ty + r * math.sin(a)
    out = adapt_scan(ranges, -math.pi, inc, 0.1, 10.0, CFG, yaw_offset_rad=yaw, offset_xy_m=(tx, ty))
    beam = int(np.argmin(out))
    assert out[beam] * RMAX == pytest.approx(math.hypot(px, py))
    assert np.sum(out < 1.0) == 1  # the rays without return stay free space
    assert abs(np.angle(np.exp(1j * (beam_angles(N)[beam] - math.atan2(py, px))))) <= math.pi / N + 1e-9
    centred = adapt_scan(ranges, -math.pi, inc, 0.1, 10.0, CFG, yaw_offset_rad=yaw)
    assert np.array_equal(centred, adapt_scan(ranges, -math.pi, inc, 0.1, 10.0, CFG, yaw, (0.0, 0.0)))


def test_an_offset_lidar_keeps_no_return_rays_free_and_puts_a_too_close_return_at_range_min():
    ranges = np.full(720, 3.0)
    ranges[0], ranges[100], ranges[200], ranges[300] = np.nan, 0.05, -np.inf, np.inf  # 0.05 < range_min
    inc = 2 * math.pi / 720
    out = adapt_scan(ranges, -math.pi, inc, 0.1, 10.0, CFG, offset_xy_m=(0.2, 0.1))
    # −inf (REP 117): an object nearer than range_min on that ray — a point 0.1 m from the lidar,
    # seen from base_link on its own bearing, never the robot's centre
    a = -math.pi + 200 * inc
    x, y = 0.1 * math.cos(a) + 0.2, 0.1 * math.sin(a) + 0.1
    near = np.argmin(out)
    assert out[near] * RMAX == pytest.approx(math.hypot(x, y), abs=1e-9) and out[near] > 0
    assert abs(beam_angles(N)[near] - math.atan2(y, x)) <= math.pi / N + 1e-9
    # NaN, below range_min and +inf are no return: none of them becomes a near point; every other
    # bin holds a 3 m return seen from base_link, 3 m ± the offset's length
    rest = np.sort(out)[1:] * RMAX
    assert rest.min() >= 3.0 - math.hypot(0.2, 0.1) - 1e-9 and rest.max() <= 3.0 + math.hypot(0.2, 0.1) + 1e-9


@pytest.mark.parametrize("range_min", [0.1, 0.0, float("nan")])
def test_a_too_close_return_is_an_obstacle_at_range_min_never_at_the_centre(range_min):
    """REP 117: −inf straight ahead is an object nearer than range_min on that bearing; a message
    without a usable range_min puts it at lidar.range_min_m."""
    r = np.full(100, np.inf)
    r[50] = -np.inf  # straight ahead
    out = adapt_scan(r, -math.pi, 2 * math.pi / 100, range_min, 5.0, CFG)
    want = range_min if range_min and math.isfinite(range_min) else CFG.lidar.range_min_m
    assert out[50] * RMAX == pytest.approx(want) and out.min() > 0
    pts = sector_points(out, CFG)
    ahead = pts[np.argmin(np.hypot(pts[:, 0], pts[:, 1]))]
    assert ahead[0] == pytest.approx(want) and abs(ahead[1]) < 1e-9


def test_an_offset_is_checked_like_the_other_mounting_values():
    with pytest.raises(ValueError, match="offset_y_m=nan"):
        adapt_scan([1.0] * 10, -0.1, 0.02, 0.1, 5.0, CFG, offset_xy_m=(0.0, math.nan))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(0.0, 30.0), min_size=1, max_size=1000), st.data())
def test_min_pooling_never_hides_a_closer_return(values, data):
    n = len(values)
    inc = 2 * math.pi / n
    ranges = np.array(values)
    out = adapt_scan(ranges, -math.pi, inc, 0.0, 30.0, CFG)
    i = data.draw(st.integers(0, n - 1))
    b = int(np.floor((-math.pi + i * inc + math.pi) / (2 * math.pi / N) + 0.5)) % N
    assert out[b] * RMAX <= min(ranges[i], RMAX) + 1e-9
    # and making one return closer never makes any output beam farther
    closer = ranges.copy()
    closer[i] *= 0.5
    out2 = adapt_scan(closer, -math.pi, inc, 0.0, 30.0, CFG)
    assert np.all(out2 <= out + 1e-12)


def test_special_values():
    n = 100
    inc = 2 * math.pi / n
    r = np.full(n, 2.5)
    r[0], r[1], r[2], r[3] = np.nan, np.inf, -np.inf, 0.05  # below range_min 0.1
    out = adapt_scan(r, -math.pi, inc, 0.1, 5.0, CFG)
    assert out[0] == 1.0 and out[1] == 1.0 and out[3] == 1.0
    assert out[2] * RMAX == pytest.approx(0.1)  # REP 117 −inf: an object nearer than range_min, at range_min
    assert out[50] == pytest.approx(0.5)


def test_partial_field_of_view_reads_no_return_outside():
    # 180° front lidar, 2 m everywhere it looks
    n = 360
    out = adapt_scan(np.full(n, 2.0), -math.pi / 2, math.pi / n, 0.1, 10.0, CFG)
    ang = beam_angles(N)
    front = np.abs(ang) < math.pi / 2 - 0.05
    back = np.abs(ang) > math.pi / 2 + 0.05
    assert np.allclose(out[front], 0.4)
    assert np.allclose(out[back], 1.0)


@pytest.mark.parametrize("bad", [dict(ranges=[]), dict(angle_increment=0.0), dict(angle_min=math.nan),
                                 dict(angle_increment=1e300), dict(angle_min=-1e20)])
def test_bad_geometry_is_a_clear_error(bad):
    kw = dict(ranges=[1.0, 2.0], angle_min=0.0, angle_increment=0.1)
    kw.update(bad)
    with pytest.raises(ValueError, match="expected"):
        adapt_scan(kw["ranges"], kw["angle_min"], kw["angle_increment"], 0.1, 5.0, CFG)


@pytest.mark.parametrize("range_min, range_max, message", [
    (10.0, 5.0, "range_max=5.0 <= range_min=10.0"),
    (6.0, 30.0, "range_min=6.0: expected below lidar.range_max_m=5.0"),
])
def test_limits_that_would_clear_every_return_are_a_clear_error(range_min, range_max, message):
    # an obstacle at 0.45 m must never read as free space because of the message's limits
    with pytest.raises(ValueError, match=re.escape(message)):
        adapt_scan([0.45] * 10, -0.1, 0.02, range_min, range_max, CFG)


@settings(max_examples=300, deadline=None)
@given(geometries(), st.integers(-4000, 4000), st.floats(0.0, 10.0))
def test_a_scan_is_refused_exactly_when_its_ranges_do_not_span_its_own_angles(geom, dropped, angle_max_shift):
    """For every geometry in range: a message whose range count disagrees with its own angle_min,
    angle_max and angle_increment by more than 1.5 beams (a driver's scan cut short, or a wrong
    increment), or that covers less than MIN_FIELD_OF_VIEW_RAD, is a ValueError naming the fields;
    every other one is accepted."""
    n, angle_min, inc, _ = geom
    angle_max = angle_min + (n - 1) * inc + angle_max_shift * inc * (1 if dropped >= 0 else -1)
    kept = max(n - abs(dropped), 0)
    mismatch = abs(angle_max - (angle_min + (kept - 1) * inc)) if kept else math.inf
    narrow = kept * abs(inc) < MIN_FIELD_OF_VIEW_RAD
    bad = kept < 1 or mismatch > 1.5 * abs(inc) + 1e-6 * max(1.0, abs(angle_max)) or narrow
    if bad:
        with pytest.raises(ValueError, match="expected"):
            check_scan_geometry(kept, angle_min, angle_max, inc)
    else:
        check_scan_geometry(kept, angle_min, angle_max, inc)
    # the corners: full 360° and 180° scans either way round, exact and one beam off, pass; cut short, fail
    for m, lo, step in ((720, -math.pi, 2 * math.pi / 720), (360, -math.pi / 2, math.pi / 360),
                        (720, math.pi, -2 * math.pi / 720)):
        for extra in (-1, 0, 1):
            check_scan_geometry(m, lo, lo + (m - 1 + extra) * step, step)
        with pytest.raises(ValueError, match="truncated or inconsistent"):
            check_scan_geometry(m - 2, lo, lo + (m - 1) * step, step)


def test_too_narrow_a_scan_names_its_coverage():
    with pytest.raises(ValueError, match=r"scan covers 0.0413° \(720 ranges × \|angle_increment\|=1e-06 rad\): "
                                         r"expected at least 90°"):
        check_scan_geometry(720, 0.0, 719e-6, 1e-6)
    with pytest.raises(ValueError, match=r"covers 0°"):  # one range, increment 0
        check_scan_geometry(1, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("range_min", [CFG.robot.radius_m, 1.0])
def test_a_range_min_beyond_the_robot_edge_is_refused(range_min):
    """Returns nearer than range_min are dropped as invalid (REP 117): at the robot's radius or
    beyond, a wall touching the robot would read as free space."""
    with pytest.raises(ValueError, match=re.escape(f"scan range_min={range_min!r}: expected below robot.radius_m")):
        adapt_scan([0.3] * 100, -math.pi, 2 * math.pi / 100, range_min, 5.0, CFG)
    adapt_scan([0.3] * 100, -math.pi, 2 * math.pi / 100, CFG.robot.radius_m * 0.99, 5.0, CFG)
