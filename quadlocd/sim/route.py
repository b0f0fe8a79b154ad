"""Reference motion of a simulated flight: route items -> a sampled position/yaw reference.

The reference is what the (simulated) pilot or autopilot commands: straight legs joined by
circular fillets with an acceleration-limited speed profile, hovers, turns on the spot,
take-off and landing. It is continuous in position and yaw and piecewise smooth; the
trajectory module smooths it further into the vehicle's true motion.

Positions are NED in metres relative to ``[origin]``; heights are metres above the floor
(floor at down = 0); yaw is rad from true north, clockwise, unwrapped (continuous).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

ACCEL_MAX_MPS2 = 1.6
"""Along-path acceleration limit of the reference, m/s^2.

Brisk indoor flying: with rotor drag, pitch reaches about 10 deg (the paper's Fig. 6a shows up to 15).
"""

LATERAL_ACCEL_MAX_MPS2 = 1.5
"""Centripetal acceleration allowed in fillet turns, m/s^2 (about 9 deg of bank)."""

FILLET_RADIUS_M = 1.2
"""Preferred corner radius, m; shrunk where legs are short."""

SPLIT_TURN_RAD = math.radians(100.0)
"""Corners sharper than this are flown as stop, turn on the spot, go."""

YAW_RATE_RADPS = math.radians(45.0)
"""Turn-on-the-spot yaw rate, rad/s."""

VERTICAL_SPEED_MPS = 0.5
"""Take-off climb rate and climb/descent rate while hovering, m/s."""

LANDING_SPEED_MPS = 0.3
"""Final descent rate, m/s."""


@dataclass(frozen=True)
class Goto:
    """Fly to ``north_m, east_m`` at ``height_m`` above the floor: nose along the path, or with
    ``heading_deg`` (rad from true north, clockwise, in degrees) held fixed, strafing as a PosHold pilot does."""

    north_m: float
    east_m: float
    height_m: float
    speed_mps: float
    heading_deg: float | None = None


@dataclass(frozen=True)
class Hover:
    """Hold position for ``duration_s``."""

    duration_s: float


@dataclass(frozen=True)
class Turn:
    """Turn on the spot to heading ``yaw_deg`` (shortest way), at ``rate_dps``."""

    yaw_deg: float
    rate_dps: float = math.degrees(YAW_RATE_RADPS)


@dataclass(frozen=True)
class Climb:
    """Climb or descend on the spot to ``height_m`` above the floor."""

    height_m: float
    speed_mps: float = VERTICAL_SPEED_MPS


RouteItem = Goto | Hover | Turn | Climb


@dataclass(frozen=True)
class Route:
    """A whole flight: resting on the floor, take-off, the items, landing, resting again."""

    start_north_m: float
    start_east_m: float
    start_yaw_deg: float
    items: Sequence[RouteItem]
    rest_height_m: float = 0.10
    ground_before_s: float = 20.0
    ground_after_s: float = 5.0
    takeoff_height_m: float = 1.5


@dataclass(frozen=True)
class Reference:
    """Sampled reference: ``t`` (s), ``p_n`` (N, 3) NED m, ``yaw`` (N,) rad unwrapped, ``airborne`` (N,) bool."""

    t: Array
    p_n: Array
    yaw: Array
    airborne: NDArray[np.bool_]


class _Builder:
    """Accumulates piecewise reference segments as dense (time, position, yaw) samples."""

    def __init__(self, dt: float, p0: Array, yaw0: float) -> None:
        self.dt = dt
        self.p: list[Array] = [p0[None, :]]
        self.yaw: list[Array] = [np.array([yaw0])]
        self.air: list[NDArray[np.bool_]] = [np.array([False])]

    @property
    def last_p(self) -> Array:
        return self.p[-1][-1]

    @property
    def last_yaw(self) -> float:
        return float(self.yaw[-1][-1])

    def _append(self, p: Array, yaw: Array, airborne: bool) -> None:
        self.p.append(p)
        self.yaw.append(yaw)
        self.air.append(np.full(len(yaw), airborne))

    def hold(self, duration_s: float, airborne: bool) -> None:
        n = round(duration_s / self.dt)
        if n > 0:
            self._append(np.repeat(self.last_p[None, :], n, axis=0), np.full(n, self.last_yaw), airborne)

    def blend(self, p1: Array, yaw1: float, duration_s: float, airborne: bool) -> None:
        """Move from the current state to (p1, yaw1) with a raised-cosine profile."""
        n = max(1, math.ceil(duration_s / self.dt))
        s = 0.5 - 0.5 * np.cos(np.pi * np.arange(1, n + 1) / n)
        p0, y0 = self.last_p, self.last_yaw
        self._append(p0 + s[:, None] * (p1 - p0), y0 + s * (yaw1 - y0), airborne)

    def turn_to(self, yaw_target: float, rate: float) -> None:
        """Turn on the spot to ``yaw_target`` (rad, any branch) the shortest way."""
        delta = math.remainder(yaw_target - self.last_yaw, 2.0 * math.pi)
        if abs(delta) < 1e-9:
            return
        # A raised cosine has peak rate pi/2 times its mean rate.
        self.blend(self.last_p, self.last_yaw + delta, 0.5 * math.pi * abs(delta) / rate, True)

    def vertical_to(self, down: float, speed: float, airborne: bool) -> None:
        p1 = self.last_p.copy()
        p1[2] = down
        dist = abs(down - self.last_p[2])
        if dist > 1e-9:
            self.blend(p1, self.last_yaw, 0.5 * math.pi * dist / speed, airborne)

    def path(self, legs: Sequence[Goto]) -> None:
        """Fly a polyline of legs without stopping (fillets at the corners), stopping at the end; nose along the
        path, or fixed at the legs' ``heading_deg`` (all legs of one path share it)."""
        pts = np.array([self.last_p] + [[g.north_m, g.east_m, -g.height_m] for g in legs])
        first_dir = pts[1, :2] - pts[0, :2]
        fixed = legs[0].heading_deg
        if fixed is not None:
            self.turn_to(math.radians(fixed), YAW_RATE_RADPS)
        elif np.linalg.norm(first_dir) > 1e-6:
            self.turn_to(math.atan2(first_dir[1], first_dir[0]), YAW_RATE_RADPS)
        s_knots, xy, vlim_geo, heading = _fillet_path(pts[:, :2], [g.speed_mps for g in legs])
        if len(s_knots) < 2:
            return
        v = _speed_profile(s_knots, vlim_geo)
        # Time at each arc-length knot (trapezoid on 1/v; v = 0 only at the two ends).
        ds = np.diff(s_knots)
        vm = 0.5 * (v[1:] + v[:-1])
        t_knots = np.concatenate([[0.0], np.cumsum(ds / np.maximum(vm, 1e-3))])
        n = max(1, math.ceil(t_knots[-1] / self.dt))
        t = np.linspace(t_knots[-1] / n, t_knots[-1], n)
        s = np.interp(t, t_knots, s_knots)
        north = np.interp(s, s_knots, xy[:, 0])
        east = np.interp(s, s_knots, xy[:, 1])
        # Height varies linearly with arc length between waypoints (projected onto the fillet path).
        leg_s = _waypoint_arclengths(pts[:, :2], s_knots, xy)
        down = np.interp(s, leg_s, pts[:, 2])
        yaw0 = self.last_yaw
        if fixed is not None:  # strafing: the nose stays where the turn above put it
            hd = np.full(len(s), yaw0)
        else:
            hd = np.interp(s, s_knots, heading)
            hd = hd - hd[0] + (yaw0 + math.remainder(hd[0] - yaw0, 2.0 * math.pi))
        self._append(np.column_stack([north, east, down]), hd, True)

    def result(self) -> Reference:
        p = np.concatenate(self.p)
        yaw = np.concatenate(self.yaw)
        air = np.concatenate(self.air)
        t = np.arange(len(yaw), dtype=np.float64) * self.dt
        return Reference(t=t, p_n=p, yaw=yaw, airborne=air)


def _fillet_path(xy_pts: Array, speeds: Sequence[float]) -> tuple[Array, Array, Array, Array]:
    """Densely sampled polyline with circular fillets.

    Returns arc-length knots (m), the (K, 2) points, a per-knot geometric speed limit (m/s:
    leg speed, or the centripetal limit in fillets), and the tangent heading (rad, unwrapped).
    """
    step = 0.02
    n_leg = len(xy_pts) - 1
    dirs = np.diff(xy_pts, axis=0)
    lengths = np.linalg.norm(dirs, axis=1)
    units = dirs / np.maximum(lengths, 1e-12)[:, None]
    # Tangent length of the fillet at each interior vertex.
    cut = np.zeros(n_leg + 1)
    radius = np.zeros(n_leg + 1)
    for i in range(1, n_leg):
        cosang = float(np.clip(units[i - 1] @ units[i], -1.0, 1.0))
        ang = math.acos(cosang)
        if ang < 1e-6:
            continue
        r = FILLET_RADIUS_M
        tlen = r * math.tan(0.5 * ang)
        limit = 0.45 * min(lengths[i - 1], lengths[i])
        if tlen > limit:
            tlen = limit
            r = tlen / math.tan(0.5 * ang)
        cut[i] = tlen
        radius[i] = r
    segs_xy: list[Array] = []
    segs_v: list[Array] = []
    for i in range(n_leg):
        a = xy_pts[i] + units[i] * cut[i]
        b = xy_pts[i + 1] - units[i] * cut[i + 1]
        length = float(np.linalg.norm(b - a))
        m = max(2, math.ceil(length / step) + 1)
        u = np.linspace(0.0, 1.0, m)
        segs_xy.append(a + u[:, None] * (b - a))
        segs_v.append(np.full(m, speeds[i]))
        if i + 1 < n_leg and cut[i + 1] > 0.0:
            d_in, d_out = units[i], units[i + 1]
            cross = d_in[0] * d_out[1] - d_in[1] * d_out[0]
            side = 1.0 if cross > 0 else -1.0
            normal = side * np.array([-d_in[1], d_in[0]])
            center = b + normal * radius[i + 1]
            a0 = math.atan2(b[1] - center[1], b[0] - center[0])
            ang = math.acos(float(np.clip(d_in @ d_out, -1.0, 1.0)))
            m = max(2, math.ceil(radius[i + 1] * ang / step) + 1)
            th = a0 + side * np.linspace(0.0, ang, m)
            arc = center + radius[i + 1] * np.column_stack([np.cos(th), np.sin(th)])
            segs_xy.append(arc)
            vturn = math.sqrt(LATERAL_ACCEL_MAX_MPS2 * radius[i + 1])
            segs_v.append(np.full(m, min(vturn, speeds[i], speeds[i + 1])))
    xy = np.concatenate(segs_xy)
    vlim = np.concatenate(segs_v)
    # Drop duplicate joints.
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-9])
    xy, vlim = xy[keep], vlim[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    d = np.diff(xy, axis=0)
    hd = np.arctan2(d[:, 1], d[:, 0])
    hd = np.unwrap(np.concatenate([hd, hd[-1:]]))
    return s, xy, vlim, hd


def _speed_profile(s: Array, vlim: Array) -> Array:
    """Acceleration-limited speed along the path, starting and ending at rest (forward/backward pass)."""
    v = vlim.copy()
    v[0] = 0.0
    v[-1] = 0.0
    ds = np.diff(s)
    for i in range(1, len(v)):
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2.0 * ACCEL_MAX_MPS2 * ds[i - 1]))
    for i in range(len(v) - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * ACCEL_MAX_MPS2 * ds[i]))
    return v


def _waypoint_arclengths(xy_pts: Array, s: Array, xy: Array) -> Array:
    """Arc length of the point of the filleted path closest to each waypoint (monotone)."""
    out = np.empty(len(xy_pts))
    lo = 0
    for i, p in enumerate(xy_pts):
        d = np.linalg.norm(xy[lo:] - p, axis=1)
        j = lo + int(np.argmin(d))
        out[i] = s[j]
        lo = j
    out[-1] = s[-1]
    return np.maximum.accumulate(out + np.arange(len(out)) * 1e-9)


def build_reference(route: Route, dt: float) -> Reference:
    """Sample the reference of a whole flight on a grid of spacing ``dt`` (s)."""
    p0 = np.array([route.start_north_m, route.start_east_m, -route.rest_height_m])
    b = _Builder(dt, p0, math.radians(route.start_yaw_deg))
    b.hold(route.ground_before_s, airborne=False)
    b.vertical_to(-route.takeoff_height_m, VERTICAL_SPEED_MPS, airborne=True)
    legs: list[Goto] = []
    for item in [*route.items, None]:
        if isinstance(item, Goto):
            if legs and item.heading_deg != legs[-1].heading_deg:  # nose-first and strafing: separate paths
                b.path(legs)
                legs = []
            legs.append(item)
            if len(legs) >= 2:
                d1 = np.array([legs[-2].north_m, legs[-2].east_m]) - (
                    np.array([legs[-3].north_m, legs[-3].east_m]) if len(legs) >= 3 else b.last_p[:2])
                d2 = np.array([item.north_m, item.east_m]) - np.array([legs[-2].north_m, legs[-2].east_m])
                if _angle_between(d1, d2) > SPLIT_TURN_RAD:
                    b.path(legs[:-1])
                    legs = [item]
            continue
        if legs:
            b.path(legs)
            legs = []
        if isinstance(item, Hover):
            b.hold(item.duration_s, airborne=True)
        elif isinstance(item, Turn):
            b.turn_to(math.radians(item.yaw_deg), math.radians(item.rate_dps))
        elif isinstance(item, Climb):
            b.vertical_to(-item.height_m, item.speed_mps, airborne=True)
    b.hold(1.0, airborne=True)
    b.vertical_to(-route.rest_height_m, LANDING_SPEED_MPS, airborne=True)
    b.hold(route.ground_after_s, airborne=False)
    return b.result()


def _angle_between(a: Array, b: Array) -> float:
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    if na < 1e-9 or nb < 1e-9:
        return 0.0
    return math.acos(float(np.clip(a @ b / (na * nb), -1.0, 1.0)))
