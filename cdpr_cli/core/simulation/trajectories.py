"""Desired end-effector motions for the simulator: p, ṗ, p̈ at arbitrary (vectorised) times.

Every trajectory is a :class:`Trajectory`, a time-ordered chain of rest-to-rest segments, so the
end-effector starts and ends every segment at rest with zero acceleration (a 5th-degree "minimum
jerk" law s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ on the path parameter, as paper §4.2). Choices made here, not in
the paper, are stated in each builder's docstring:

* :func:`line` — paper §4.2: p_i = [0.89, 0.84, 0.95] m → p_f = [1.0, 1.0, 1.5] m
  (:func:`line_about` moves it with another robot's home).
* :func:`circle` — paper §5.5: radius 0.4 m, 4 s, centred on the robot's home pose, horizontal.
* :func:`spiral` — paper §5.6 (an ascending spiral; the paper gives no numbers): radius 0.3 m,
  2 turns, rising 0.3 m, 8 s.
* :func:`waypoints` — rest-to-rest straight segments through user points.

Times before the start hold the first pose, times after the end hold the last pose.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

PAPER_LINE_START = (0.89, 0.84, 0.95)  # m, paper §4.2
PAPER_LINE_END = (1.0, 1.0, 1.5)  # m, paper §4.2
PAPER_HOME = (0.845, 0.8875, 0.95)  # m, the paper robot's home (cdpr_cli/robots/paper.toml), the line's reference
CIRCLE_RADIUS = 0.4  # m, paper §5.5
SPIRAL_RADIUS = 0.3  # m, chosen here (paper §5.6 gives no numbers), as is the rise
SPIRAL_RISE = 0.3  # m
DEFAULT_REST = 0.5  # s of rest before and after the motion
DEFAULT_APPROACH = 1.5  # s for the line from home to a path's start (and back)


def quintic(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rest-to-rest 5th-degree law s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ on τ ∈ [0, 1] and its τ-derivatives.

    s(0) = 0, s(1) = 1, s' = s'' = 0 at both ends (clipped outside [0, 1]).
    """
    tau = np.clip(tau, 0.0, 1.0)
    t2 = tau * tau
    s = t2 * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
    ds = 30.0 * t2 * (1.0 - tau) ** 2
    dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau)
    return s, ds, dds


@dataclass(frozen=True)
class Segment:
    """One rest-to-rest piece lasting ``duration`` s.

    ``kind`` "line": straight from ``start`` to ``end``. ``kind`` "helix": about the vertical axis
    through ``centre`` with ``radius``, from angle ``phi0`` over ``sweep`` rad, rising ``rise`` m
    (a circle when ``rise`` = 0); the start point is centre + radius [cos φ0, sin φ0, 0].
    A line with ``start == end`` is a rest.
    """

    kind: str
    duration: float
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    end: tuple[float, float, float] = (0.0, 0.0, 0.0)
    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.0
    phi0: float = 0.0
    sweep: float = 0.0
    rise: float = 0.0

    def evaluate(self, tl: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """p, ṗ, p̈ (each (N, 3)) at local times ``tl`` (N,) ∈ [0, duration]."""
        T = self.duration
        s, ds, dds = quintic(tl / T) if T > 0 else (np.ones_like(tl), np.zeros_like(tl), np.zeros_like(tl))
        sd, sdd = ds / T if T > 0 else ds, dds / T**2 if T > 0 else dds
        if self.kind == "line":
            a, b = np.asarray(self.start), np.asarray(self.end)
            return a + np.outer(s, b - a), np.outer(sd, b - a), np.outer(sdd, b - a)
        R, c = self.radius, np.asarray(self.centre)
        phi = self.phi0 + self.sweep * s
        w, wd = self.sweep * sd, self.sweep * sdd  # φ̇, φ̈
        cos, sin = np.cos(phi), np.sin(phi)
        p = np.column_stack([c[0] + R * cos, c[1] + R * sin, c[2] + self.rise * s])
        v = np.column_stack([-R * sin * w, R * cos * w, self.rise * sd])
        a = np.column_stack([-R * (cos * w * w + sin * wd), R * (cos * wd - sin * w * w), self.rise * sdd])
        return p, v, a

    def end_point(self) -> np.ndarray:
        p, _, _ = self.evaluate(np.array([self.duration]))
        return p[0]


@dataclass(frozen=True)
class Trajectory:
    """A chain of :class:`Segment` s; ``evaluate(t)`` gives p, ṗ, p̈ at any times (vectorised)."""

    name: str
    segments: tuple[Segment, ...]

    @property
    def duration(self) -> float:
        return float(sum(seg.duration for seg in self.segments))

    @property
    def start(self) -> np.ndarray:
        p, _, _ = self.evaluate(np.array([0.0]))
        return p[0]

    def evaluate(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """p, ṗ, p̈ of shape (N, 3) at times ``t`` (N,) in seconds from the trajectory's start."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        p = np.empty((t.size, 3))
        v = np.empty((t.size, 3))
        a = np.empty((t.size, 3))
        edges = np.concatenate([[0.0], np.cumsum([seg.duration for seg in self.segments])])
        idx = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(self.segments) - 1)
        for k, seg in enumerate(self.segments):
            sel = idx == k
            if np.any(sel):
                p[sel], v[sel], a[sel] = seg.evaluate(np.clip(t[sel] - edges[k], 0.0, seg.duration))
        return p, v, a


def _rest(point: np.ndarray, duration: float) -> Segment:
    pt = tuple(float(x) for x in point)
    return Segment("line", float(duration), start=pt, end=pt)


def _line(a: np.ndarray, b: np.ndarray, duration: float) -> Segment:
    return Segment("line", float(duration), start=tuple(float(x) for x in a), end=tuple(float(x) for x in b))


def _positive(name: str, value: float) -> float:
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive number of seconds, not {value!r}")
    return float(value)


def line(
    start: Sequence[float] = PAPER_LINE_START, end: Sequence[float] = PAPER_LINE_END,
    duration: float = 2.0, rest: float = DEFAULT_REST,
) -> Trajectory:
    """Paper §4.2: rest-to-rest straight line by a 5th-degree law, with ``rest`` s still before and after.

    The paper does not give the motion time; 2 s (peak speed 0.55 m/s, peak acceleration 0.84 m/s²)
    is chosen here.
    """
    a, b = np.asarray(start, float), np.asarray(end, float)
    return Trajectory("line", (_rest(a, rest), _line(a, b, _positive("duration", duration)), _rest(b, rest)))


def line_about(home: Sequence[float], scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The paper's line (start, end) for a robot whose home is ``home``: home + scale·(p − paper home).

    Written as p + (home − paper home) + (scale − 1)(p − paper home), so on the paper robot (its home,
    scale 1) it is the paper's two points exactly.
    """
    h0 = np.asarray(PAPER_HOME, float)
    shift = np.asarray(home, float) - h0
    a, b = (np.asarray(q, float) for q in (PAPER_LINE_START, PAPER_LINE_END))
    return a + shift + (scale - 1.0) * (a - h0), b + shift + (scale - 1.0) * (b - h0)


def _helix_with_approach(
    name: str, home: np.ndarray, radius: float, sweep: float, rise: float, duration: float,
    approach: float, rest: float,
) -> Trajectory:
    home = np.asarray(home, float)
    path = Segment("helix", _positive("duration", duration), centre=tuple(float(x) for x in home),
                   radius=float(radius), phi0=0.0, sweep=float(sweep), rise=float(rise))
    p0 = home + [radius, 0.0, 0.0]
    p1 = path.end_point()
    return Trajectory(name, (
        _rest(home, rest), _line(home, p0, _positive("approach", approach)), path,
        _line(p1, home, approach), _rest(home, rest),
    ))


def circle(
    home: Sequence[float], radius: float = CIRCLE_RADIUS, duration: float = 4.0,
    approach: float = DEFAULT_APPROACH, rest: float = DEFAULT_REST,
) -> Trajectory:
    """Paper §5.5: a horizontal circle of ``radius`` (0.4 m) in ``duration`` (4 s), centred on home.

    As in the paper, a rest-to-rest line leads from home to the circle's start, home + [radius, 0, 0],
    and another leads back at the end (each ``approach`` s, 1.5 s by default). The circle is travelled
    once anticlockwise (seen from above) with the 5th-degree law on the angle, so it too starts and
    ends at rest. With the defaults the peak speed is 1.18 m/s and the peak horizontal acceleration
    3.47 m/s².
    """
    return _helix_with_approach("circle", np.asarray(home, float), radius, 2.0 * np.pi, 0.0, duration,
                                approach, rest)


def spiral(
    home: Sequence[float], radius: float = SPIRAL_RADIUS, turns: float = 2.0, rise: float = SPIRAL_RISE,
    duration: float = 8.0, approach: float = DEFAULT_APPROACH, rest: float = DEFAULT_REST,
) -> Trajectory:
    """Paper §5.6: an ascending spiral (helix) about the vertical through home.

    The paper gives no dimensions; chosen here: ``radius`` 0.3 m, ``turns`` 2, ``rise`` 0.3 m upward
    from home height, ``duration`` 8 s, one 5th-degree law driving both the angle and the height (peak
    speed 0.89 m/s, peak acceleration 2.60 m/s²). The
    same rest-to-rest approach and return lines as :func:`circle` (home → home + [radius, 0, 0] and
    from the top of the spiral back to home).
    """
    return _helix_with_approach("spiral", np.asarray(home, float), radius, 2.0 * np.pi * turns, rise,
                                duration, approach, rest)


def waypoints(
    start: Sequence[float], points: Sequence[Sequence[float]], durations: Sequence[float],
    dwell: Sequence[float] | None = None, rest: float = DEFAULT_REST, total: float | None = None,
) -> Trajectory:
    """Rest-to-rest straight segments from ``start`` through ``points`` (each reached in ``durations[k]`` s).

    ``dwell[k]`` s of rest follow the arrival at point k (default 0). ``total``, when given, rescales
    the motion durations (not the dwells) so that they add up to it (the ``--duration`` option).
    """
    pts = np.asarray(points, float).reshape(-1, 3)
    dur = np.asarray(durations, float).reshape(-1)
    if len(pts) == 0 or len(dur) != len(pts):
        raise ValueError("waypoints need one duration per point")
    for k, d in enumerate(dur):
        _positive(f"duration of waypoint {k + 1}", d)
    if total is not None:
        dur = dur * (_positive("duration", total) / dur.sum())
    dw = np.zeros(len(pts)) if dwell is None else np.asarray(dwell, float).reshape(-1)
    segs = [_rest(np.asarray(start, float), rest)]
    prev = np.asarray(start, float)
    for k in range(len(pts)):
        segs.append(_line(prev, pts[k], dur[k]))
        if dw[k] > 0:
            segs.append(_rest(pts[k], dw[k]))
        prev = pts[k]
    segs.append(_rest(prev, rest))
    return Trajectory("waypoints", tuple(segs))
