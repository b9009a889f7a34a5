"""demo.png: the episode it shows, and that nothing after the stop is in it (cli.demo_figure)."""
import numpy as np
import pytest
from matplotlib.figure import Figure

from dynshield_ros.cli import demo_figure
from dynshield_ros.cli.demo_figure import RunTrace, episode_view

DT = 200_000_000  # ns
S = 1e-9


def _ev(kind, step, **kw):
    return {"event": kind, "sim_time_s": step * DT * S, "step": step, **kw}


def run_trace(new_events: bool = True, cutoff_step: int = 35, after_s: float = 3.0) -> RunTrace:
    """Three episodes: 1 (steps 0-10, collision), 2 (10-30, time limit: the longest), 3 (30 until
    the stop at `cutoff_step`); the loop goes on `after_s` past the stop, as the demo's does while it
    winds down. Episode 2 reaches goal G1 at step 18 (then G2 is pending)."""
    tr = RunTrace(DT, cutoff_ns=cutoff_step * DT)
    g0, g1, g2, g3 = (3.0, 3.0), (1.0, -2.0), (-3.0, 0.5), (2.0, 2.0)
    resets = {0: g0, 10: g1, 30: g3}
    end = cutoff_step + int(after_s / (DT * S))
    for k, goal in resets.items():
        tr.events.append(_ev("reset", k, goal=list(goal)))
        tr.obstacles.append((k * DT, {"circles": [[float(k) / 10, 0.0, 0.3]], "boxes": []}))
    tr.events.append(_ev("collision", 10, pose=[9.0, 9.0, 0.0]))
    tr.end_poses.append((10 * DT, 9.0, 9.0))
    reached = _ev("goal_reached", 18, pose=[1.0, -1.9, 0.0], **(
        {"goal": list(g1), "next_goal": list(g2)} if new_events else {"goal": list(g2)}))
    tr.events.append(reached)
    tr.events.append(_ev("time_limit", 30, pose=[-1.0, 0.0, 0.0]))
    tr.end_poses.append((30 * DT, -1.0, 0.0))
    tr.events.sort(key=lambda e: (e["sim_time_s"], e["event"] != "collision" and e["event"] != "time_limit"))
    goal = None
    for k in range(end + 1):
        t = k * DT
        goal = resets.get(k, g2 if k == 18 else goal)
        tr.goals.append((t, *goal)) if not tr.goals or tr.goals[-1][1:] != goal else None
        tr.poses.append((t, 0.1 * k, 0.0))
        tr.weights.append((t, [0.01 if k % 2 else 100.0, 1.0, 0.1 if k % 2 else 1.0, 0.5, 0.5, 0.5]))
        tr.task.append((t, 0.4, 0.0))
        # the shield changes a_RL at steps 20-22; /cmd_vel may arrive stamped a tick late
        tr.applied.append((t + (DT if k % 3 == 0 else 0), 0.1 if 20 <= k <= 22 else 0.4, 0.0))
    return tr


def test_the_longest_episode_is_shown_not_the_last():
    v = episode_view(run_trace())
    assert (v.number, v.n_episodes, v.steps, v.end) == (2, 3, 20, "time_limit")
    assert v.start_s == pytest.approx(2.0) and v.end_s == pytest.approx(6.0)
    # its own poses (the reset observation at 2.0 s is its first; 6.0 s is the next episode's), then
    # the pose it ended in; its own obstacles
    np.testing.assert_allclose(v.trajectory[:, 0], [0.1 * k for k in range(10, 30)] + [-1.0])
    assert v.obstacles["circles"] == [[1.0, 0.0, 0.3]]
    assert v.weights_t_s.min() == pytest.approx(2.0) and v.weights_t_s.max() == pytest.approx(5.8)
    assert len(v.weights) == 20 and len(v.cmd_t_s) == 20


@pytest.mark.parametrize("new_events", [True, False])
def test_the_goal_reached_and_the_pending_goal(new_events):
    """With goal/next_goal in the event, or from a simulator that sent the next goal as `goal`."""
    v = episode_view(run_trace(new_events))
    assert v.goals == [(1.0, -2.0, True), (-3.0, 0.5, False)]  # the pending one is drawn too
    assert v.goal_times_s == [pytest.approx(3.6)]


def test_nothing_after_the_stop():
    """The last episode, longest when the run stops late: its data end at the stop (the loop ran on
    3 s longer), commands and weights strictly before it (what answers the tick at the stop is after it)."""
    tr = run_trace(cutoff_step=60)
    v = episode_view(tr)
    assert (v.number, v.end, v.steps) == (3, "stop", 30) and v.end_s == pytest.approx(12.0)
    assert v.trajectory[:, 0].max() == pytest.approx(6.0)  # the pose at the stop, none after it
    assert v.weights_t_s.max() == pytest.approx(11.8) and v.cmd_t_s.max() == pytest.approx(11.8)
    assert v.goals == [(2.0, 2.0, False)]
    assert episode_view(RunTrace(DT, cutoff_ns=0)).steps == 0


def test_raw_and_smoothed_weights_r0_on_its_log_scale():
    v = episode_view(run_trace())
    raw, sm = v.weights, v.weights_smooth
    assert set(np.round(raw[:, 0], 6)) == {0.01, 100.0}
    mid = slice(5, 15)  # away from the ends of the centred window
    np.testing.assert_allclose(sm[mid, 0], 1.0, rtol=0.6)  # geometric: between 10^-2 and 10^2, about 1
    np.testing.assert_allclose(sm[mid, 2], 0.55, atol=0.06)
    np.testing.assert_allclose(sm[:, 3], 0.5)


def test_the_interventions_pair_each_tick_by_order_not_by_arrival_time():
    v = episode_view(run_trace())
    assert np.flatnonzero(v.intervened).tolist() == [10, 11, 12]  # steps 20-22 of the episode from 10
    np.testing.assert_allclose(v.task, [[0.4, 0.0]] * 20)


@pytest.fixture
def drawn(monkeypatch, tmp_path):
    """drawn(mode) → the matplotlib Figure demo_figure.draw saves."""
    figs = []
    save = Figure.savefig
    monkeypatch.setattr(Figure, "savefig", lambda fig, *a, **k: (figs.append(fig), save(fig, *a, **k))[1])

    def draw(mode, trace=None):
        demo_figure.draw(trace or run_trace(), str(tmp_path / f"{mode}.png"), "env1", mode,
                         {"goals": 1, "collisions": 1}, 35)
        return figs[-1]

    return draw


def _overlaps(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


@pytest.mark.parametrize("mode", ["dynamic", "tuned", "passthrough"])
def test_the_figure_draws_the_episode_with_its_legends_off_the_data(drawn, mode):
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415

    fig = drawn(mode)
    FigureCanvasAgg(fig).draw()  # the figure was saved and closed: lay it out again to measure it
    ax_map, top, bottom = fig.axes
    assert "episode 2 of 3" in ax_map.get_title()
    pending = [ln for ln in ax_map.lines if ln.get_label() == "pending goal"]
    assert pending and tuple(pending[0].get_xydata()[0]) == (-3.0, 0.5)
    r = fig.canvas.get_renderer()
    for ax in (ax_map, top, bottom):
        leg = ax.get_legend()
        assert leg is not None and not _overlaps(leg.get_window_extent(r), ax.get_window_extent(r)), mode
    for ax in (top, bottom):  # the episode's time span, a little wider; nothing of other episodes
        lo, hi = ax.get_xlim()
        assert 1.9 < lo < 2.0 and 6.0 < hi < 6.1
        data = [ln.get_xdata() for ln in ax.lines if len(ln.get_xdata()) > 2]
        assert data and all(2.0 <= min(x) and max(x) < 6.0 for x in data), mode  # not empty axes
    if mode == "dynamic":  # raw faint beside the smoothed bold
        alphas = sorted({ln.get_alpha() or 1.0 for ln in top.lines if len(ln.get_xdata()) > 2})
        assert alphas[0] < 0.5 and alphas[-1] == 1.0
    else:
        assert "changed a_RL at 3 of 20 ticks" in top.get_title()
