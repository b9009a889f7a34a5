"""The demo's figure, `demo.png`: what it is drawn from (`RunTrace`, filled by the demo's monitor),
the episode it shows (`episode_view`) and the drawing (`draw`). No ROS here.

The figure shows one episode, the longest up to the stop (the first of equally long ones): on the
left its trajectory with the obstacles, the goals it reached and the goal still pending; on the
right, over that episode's sim time, what the shield mode has — the supervisor's obstacle weights
ω_j and R0 (dynamic), or the task agent's command a_RL against the applied a_MPC and the ticks
where the shield changed it (tuned, passthrough) — with the episode's start, its end and its goals
marked. Nothing after the stop is drawn.

Episodes by sim time: an episode starts at its `reset` event; a message stamped at or after that
time and before the next reset belongs to it (the reset observation shares its time with the end
of the episode before, which the simulator publishes only as an event, with its pose).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

SMOOTHING_S = 2.0
"""Width [s] of the centred moving average drawn bold over the raw weights."""
INTERVENTION_TOL = 1e-3
"""An applied command component differing from a_RL by more than this is an intervention [m/s, rad/s]."""
ENDS = ("collision", "stuck", "time_limit")
SECTOR_NAMES = ("behind-right", "front-right", "front-left", "behind-left")
"""Where sector j of M = 4 lies (sector 1 starts at −π, behind the robot)."""


@dataclass
class RunTrace:
    """What the demo saw, by sim time [ns]. Lists are in arrival order."""

    dt_ns: int
    """Control period [ns]."""
    poses: list[tuple[int, float, float]] = field(default_factory=list)
    """(stamp, x, y) [m] of each /odom."""
    end_poses: list[tuple[int, float, float]] = field(default_factory=list)
    """(time, x, y) [m] of the pose each ended episode ended in (its end event's; it has no /odom)."""
    goals: list[tuple[int, float, float]] = field(default_factory=list)
    """(stamp, x, y) [m] of each /goal_pose that changed the goal."""
    events: list[dict[str, Any]] = field(default_factory=list)
    """/episode/events as JSON objects (sim_time_s, event, ...), without the reset's obstacles."""
    obstacles: list[tuple[int, dict]] = field(default_factory=list)
    """(time of the reset, its `obstacles`: circles (x, y, r), boxes (cx, cy, hx, hy, yaw))."""
    weights: list[tuple[int, list[float]]] = field(default_factory=list)
    """(sim time of the /clock before it was published, [r_v, r_ω, ω_1..ω_M]) of each /shield/weights."""
    task: list[tuple[int, float, float]] = field(default_factory=list)
    """(sim time of the /clock before it was published, v [m/s], ω [rad/s]) of each /task/cmd_vel (a_RL)."""
    applied: list[tuple[int, float, float]] = field(default_factory=list)
    """(the stamp of the scan it answers, or for a watchdog's the sim time of the /clock before it
    was published, v, ω) of each /cmd_vel (a_MPC)."""
    cutoff_ns: int | None = None
    """Sim time the run stopped at (None: the latest seen)."""

    @property
    def end_ns(self) -> int:
        if self.cutoff_ns is not None:
            return self.cutoff_ns
        seen = [t for lst in (self.poses, self.goals, self.weights, self.task, self.applied) for t, *_ in lst]
        return max(seen + [event_ns(e) for e in self.events], default=0)


def event_ns(ev: dict) -> int:
    """An event's sim time [ns] (its `sim_time_s`; 0 when it has none)."""
    try:
        return int(round(float(ev.get("sim_time_s", 0.0)) * 1e9))
    except (TypeError, ValueError, OverflowError):
        return 0


@dataclass
class EpisodeView:
    """The episode the figure shows, with everything drawn of it (times in s of sim time)."""

    number: int
    """1-based, in the order of the run's episodes."""
    n_episodes: int
    start_s: float
    end_s: float
    end: str
    """What ended it: collision, stuck, time_limit, or stop (the run stopped during it)."""
    steps: int
    trajectory: np.ndarray
    """(K, 2) positions [m], the final one included."""
    goals: list[tuple[float, float, bool]]
    """(x, y, reached) of each goal of the episode; the last unreached one is the pending goal."""
    goal_times_s: list[float]
    obstacles: dict
    weights_t_s: np.ndarray
    weights: np.ndarray
    """(K, 2 + M) the supervisor's raw weights (r_v, r_ω, ω_1..ω_M)."""
    weights_smooth: np.ndarray
    """The same, centred moving average over SMOOTHING_S (R0 on its log scale)."""
    cmd_t_s: np.ndarray
    task: np.ndarray
    """(K, 2) a_RL of each tick."""
    applied: np.ndarray
    """(K, 2) a_MPC of each tick."""
    intervened: np.ndarray
    """(K,) bool: the shield changed a_RL by more than INTERVENTION_TOL."""


def smooth(x: np.ndarray, window: int) -> np.ndarray:
    """Centred moving average of the rows of `x` over `window` samples (fewer at the ends)."""
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    if n == 0:
        return x.copy()
    h = max(int(window), 1) // 2
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
    lo, hi = np.clip(np.arange(n) - h, 0, n), np.clip(np.arange(n) + h + 1, 0, n)
    return (c[hi] - c[lo]) / (hi - lo).reshape((-1,) + (1,) * (x.ndim - 1))


def smooth_weights(w: np.ndarray, window: int) -> np.ndarray:
    """`smooth` of (K, 2 + M) weights, R0 (the first two) on its log scale, as it is drawn."""
    w = np.asarray(w, dtype=np.float64)
    if w.size == 0:
        return w.copy()
    out = smooth(w, window)
    out[:, :2] = 10.0 ** smooth(np.log10(np.maximum(w[:, :2], 1e-12)), window)
    return out


def _episodes(trace: RunTrace) -> list[tuple[int, int, str]]:
    """(start, end, what ended it) [ns] of each episode begun up to the stop."""
    stop = trace.end_ns
    starts = sorted({event_ns(e) for e in trace.events if e.get("event") == "reset" and event_ns(e) <= stop}) or [0]
    out = []
    for k, start in enumerate(starts):
        end = starts[k + 1] if k + 1 < len(starts) else stop
        ended = [e for e in trace.events if e.get("event") in ENDS and start < event_ns(e) <= end]
        out.append((start, end, str(ended[0]["event"]) if ended else "stop" if k + 1 == len(starts) else "?"))
    return out


def _index(times: list[int], starts: list[int]) -> np.ndarray:
    """The episode (0-based) each time belongs to: the last one started at or before it."""
    return np.searchsorted(np.asarray(starts), np.asarray(times, dtype=np.int64), side="right") - 1


def counted(n: int, word: str) -> str:
    """'1 goal', '3 goals'."""
    return f"{n} {word}{'s' * (n != 1)}"


def episode_view(trace: RunTrace) -> EpisodeView | None:
    """The longest episode up to the stop and what the figure draws of it; None before any data."""
    eps = _episodes(trace)
    if not eps:
        return None
    k = max(range(len(eps)), key=lambda i: eps[i][1] - eps[i][0])  # the first of the longest
    start, end, ended = eps[k]
    starts = [e[0] for e in eps]
    stop = trace.end_ns

    def mine(items, before_stop: bool):
        """The items of episode k: at its start or later, before the next; up to the stop
        (`before_stop`: strictly before it, what answers a tick at the stop is after it)."""
        items = [it for it in items if (it[0] < stop if before_stop else it[0] <= stop)]
        if not items:
            return []
        idx = _index([it[0] for it in items], starts)
        return [it for it, i in zip(items, idx) if i == k]

    traj = [(x, y) for _t, x, y in mine(trace.poses, False)]
    traj += [(x, y) for t, x, y in trace.end_poses if start < t <= end and ended in ENDS]
    goals = mine(trace.goals, False)
    reached_at, reached_xy = [], []
    for ev in trace.events:
        t = event_ns(ev)
        if ev.get("event") != "goal_reached" or not (start <= t <= min(end, stop)):
            continue
        reached_at.append(t * 1e-9)
        xy = ev.get("goal") if "next_goal" in ev else None  # an older simulator sent the next goal only
        if not (isinstance(xy, list) and len(xy) >= 2):
            before = [g for g in goals if g[0] < t]
            xy = list(before[-1][1:]) if before else None
        if xy is not None:
            reached_xy.append((float(xy[0]), float(xy[1])))
    goal_rows = [(x, y, any(np.hypot(x - a, y - b) < 0.05 for a, b in reached_xy)) for _t, x, y in goals]
    obstacles = next((o for t, o in sorted(trace.obstacles, key=lambda p: p[0], reverse=True) if t <= start), {})

    w = mine(trace.weights, True)
    wt = np.array([t for t, _ in w], dtype=np.float64) * 1e-9
    lengths = {len(v) for _t, v in w}
    W = np.array([v for _t, v in w], dtype=np.float64) if len(lengths) == 1 else np.zeros((0, 0))
    if W.size == 0:
        wt = np.zeros(0)
    window = max(1, int(round(SMOOTHING_S * 1e9 / max(trace.dt_ns, 1))) | 1)
    # one a_MPC per a_RL in lockstep: the i-th /cmd_vel answers the i-th /task/cmd_vel (arrival
    # times can differ by a tick where /clock overtakes /cmd_vel); the tick's time is a_RL's
    pairs = [(a, b) for a, b in zip(trace.task, trace.applied)]
    pairs = mine([(a[0], a, b) for a, b in pairs], True)
    ct = np.array([a[0] for _t, a, _b in pairs], dtype=np.float64) * 1e-9
    task = np.array([a[1:] for _t, a, _b in pairs], dtype=np.float64).reshape(-1, 2)
    applied = np.array([b[1:] for _t, _a, b in pairs], dtype=np.float64).reshape(-1, 2)
    return EpisodeView(
        number=k + 1, n_episodes=len(eps), start_s=start * 1e-9, end_s=end * 1e-9, end=ended,
        steps=int(round((end - start) / max(trace.dt_ns, 1))), trajectory=np.array(traj, dtype=np.float64).reshape(-1, 2),
        goals=goal_rows, goal_times_s=reached_at, obstacles=obstacles, weights_t_s=wt, weights=W,
        weights_smooth=smooth_weights(W, window), cmd_t_s=ct, task=task, applied=applied,
        intervened=np.any(np.abs(applied - task) > INTERVENTION_TOL, axis=1))


def draw(trace: RunTrace, path: str, env: str, mode: str, tally: dict, steps: int) -> str:
    """Write demo.png to `path`; `tally` (goals, collisions) and `steps` are the run's."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    view = episode_view(trace)
    fig = plt.figure(figsize=(15, 7.6), layout="constrained")
    grid = fig.add_gridspec(2, 2, width_ratios=(1.0, 1.15))
    ax = fig.add_subplot(grid[:, 0])
    top = fig.add_subplot(grid[0, 1])
    bottom = fig.add_subplot(grid[1, 1], sharex=top)
    fig.suptitle(f"{env}, {mode} shield: {counted(tally.get('goals', 0), 'goal')}, "
                 f"{counted(tally.get('collisions', 0), 'collision')} in {steps} steps")
    if view is None:
        for a in (ax, top, bottom):
            a.text(0.5, 0.5, "nothing recorded before the stop", ha="center", transform=a.transAxes)
        fig.savefig(path, dpi=100, bbox_inches="tight")
        plt.close(fig)
        return path
    _draw_map(ax, view)
    if mode == "dynamic":
        _draw_weights(top, bottom, view)
    else:
        _draw_interventions(top, bottom, view, mode)
    _mark_episode(top, view, labels=True)
    _mark_episode(bottom, view)
    for a in (top, bottom):  # beside the panel, never over the data
        if a.get_legend_handles_labels()[0]:
            a.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False, borderaxespad=0.0)
    bottom.set_xlabel("sim time [s]")
    top.tick_params(labelbottom=False)
    fig.savefig(path, dpi=100, bbox_inches="tight")  # the legends outside the axes included
    plt.close(fig)
    return path


def _draw_map(ax, view: EpisodeView) -> None:
    from matplotlib.patches import Circle, Rectangle  # noqa: PLC0415
    from matplotlib.transforms import Affine2D  # noqa: PLC0415

    for x, y, r in view.obstacles.get("circles", []):
        ax.add_patch(Circle((x, y), r, color="tab:blue", alpha=0.6))
    for cx, cy, hx, hy, yaw in view.obstacles.get("boxes", []):
        rect = Rectangle((-hx, -hy), 2 * hx, 2 * hy, color="tab:blue", alpha=0.6)
        rect.set_transform(Affine2D().rotate(yaw).translate(cx, cy) + ax.transData)
        ax.add_patch(rect)
    tr = view.trajectory
    if len(tr):
        ax.plot(tr[:, 0], tr[:, 1], "-", color="tab:purple", lw=2, label="trajectory")
        ax.plot(tr[0, 0], tr[0, 1], "o", color="k", label="start")
        ax.plot(tr[-1, 0], tr[-1, 1], "X" if view.end == "collision" else "s", color="tab:red" if
                view.end == "collision" else "k", ms=9, label=f"end ({view.end.replace('_', ' ')})")
    for x, y, reached in view.goals:
        ax.plot(x, y, "*", ms=16, color="tab:green" if reached else "tab:orange", mec="k", mew=0.6,
                label="goal reached" if reached else "pending goal", zorder=5)
    handles, labels = ax.get_legend_handles_labels()
    uniq = dict(zip(labels, handles))
    # below the arena, never over it: a pending goal may be anywhere inside
    ax.legend(uniq.values(), uniq.keys(), loc="upper center", bbox_to_anchor=(0.5, -0.06), ncol=3, fontsize=9,
              frameon=False)
    ax.set_aspect("equal")
    ax.set_xlim(-4.6, 4.6)
    ax.set_ylim(-4.6, 4.6)
    ax.set_title(f"episode {view.number} of {view.n_episodes} (the longest: {view.steps} steps, "
                 f"{sum(g[2] for g in view.goals)} goals, end: {view.end.replace('_', ' ')})")


def _draw_weights(top, bottom, view: EpisodeView) -> None:
    t, W, S = view.weights_t_s, view.weights, view.weights_smooth
    if W.size == 0:
        for a in (top, bottom):
            a.text(0.5, 0.5, "no supervisor weights in this episode", ha="center", transform=a.transAxes)
        return
    m = W.shape[1] - 2
    for j in range(m):
        c = f"C{j}"
        name = SECTOR_NAMES[j] if m == len(SECTOR_NAMES) else f"sector {j + 1}"
        top.plot(t, W[:, 2 + j], color=c, lw=0.8, alpha=0.25)
        top.plot(t, S[:, 2 + j], color=c, lw=2.2, label=f"ω_{j + 1} ({name})")
    top.set_ylabel("obstacle weight ω_j")
    top.set_title(f"supervisor weights: raw (faint), {SMOOTHING_S:g} s moving average (bold)", fontsize=10)
    for j, name in enumerate(("r_v", "r_ω")):
        c = f"C{m + j}"
        bottom.semilogy(t, W[:, j], color=c, lw=0.8, alpha=0.25)
        bottom.semilogy(t, S[:, j], color=c, lw=2.2, label=name)
    bottom.set_ylabel("R0 (tracking weight)")



def _draw_interventions(top, bottom, view: EpisodeView, mode: str) -> None:
    t, a, u, hit = view.cmd_t_s, view.task, view.applied, view.intervened
    if len(t) == 0:
        for ax in (top, bottom):
            ax.text(0.5, 0.5, "no commands in this episode", ha="center", transform=ax.transAxes)
        return
    who = "the tuned shield" if mode == "tuned" else "passthrough (clipping to the bounds)"
    for ax, i, name in ((top, 0, "v [m/s]"), (bottom, 1, "ω [rad/s]")):
        ax.plot(t, a[:, i], color="tab:gray", lw=1.0, ls="--", label="a_RL (task agent)")
        ax.plot(t, u[:, i], color="tab:purple", lw=1.6, label="a_MPC (applied)")
        ax.plot(t[hit], u[hit, i], "o", color="tab:red", ms=3, label="changed by the shield")
        ax.set_ylabel(name)
    top.set_title(f"{who} changed a_RL at {int(hit.sum())} of {len(t)} ticks", fontsize=10)


def _mark_episode(ax, view: EpisodeView, labels: bool = False) -> None:
    """The episode's start and end (dashed, named with `labels`) and its goals (dotted green) on a
    time axis a little wider than the episode."""
    import matplotlib.transforms as mtransforms  # noqa: PLC0415

    span = max(view.end_s - view.start_s, 1e-3)
    on_top = mtransforms.blended_transform_factory(ax.transData, ax.transAxes)
    for i, (x, text, ha) in enumerate(((view.start_s, "episode start", "left"),
                                       (view.end_s, f"end: {view.end.replace('_', ' ')}", "right"))):
        ax.axvline(x, color="k", ls="--", lw=1.0, alpha=0.7, label="episode start, end" if labels and i == 0 else None)
        if labels:
            ax.text(x, 0.97, f" {text} ", transform=on_top, ha=ha, va="top", fontsize=8,
                    bbox={"fc": "white", "ec": "none", "alpha": 0.7, "pad": 1})
    for i, x in enumerate(view.goal_times_s):
        ax.axvline(x, color="tab:green", ls=":", lw=1.4, label="goal reached" if labels and i == 0 else None)
    ax.set_xlim(view.start_s - 0.02 * span, view.end_s + 0.02 * span)
    ax.grid(alpha=0.25)
