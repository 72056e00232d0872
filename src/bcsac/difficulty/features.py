"""Per-segment difficulty features from the LOGGED scene (never from a planner's rollout).

Reading the scenes is :mod:`bcsac.difficulty.feature_io`. The math here
(:func:`compute_features`) is pure numpy on padded arrays, vectorised over segments, agents and
steps; the only Python loop is over chunks of segments, which bounds the memory of the
(segment, agent, step, path point) distance arrays.

Every feature, its unit and its definition is listed in :data:`FEATURES` and in
``docs/difficulty.md``.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np

from bcsac.difficulty.config import DifficultyConfig
from bcsac.schema import AgentType, enum_names

log = logging.getLogger(__name__)


FEATURES: tuple[tuple[str, str], ...] = (
    ("ego_speed_mean_mps", "mean logged ego speed"),
    ("ego_speed_max_mps", "max logged ego speed"),
    ("ego_speed_min_mps", "min logged ego speed"),
    ("ego_stopped_s", "time the logged ego is slower than 0.5 m/s"),
    ("ego_accel_max_abs_mps2", "max |d speed / dt|"),
    ("ego_decel_max_mps2", "max braking, -d speed / dt (0 if it never slows)"),
    ("ego_yaw_rate_max_abs_radps", "max |d heading / dt| (unwrapped heading)"),
    ("gap_min_m", "min over agents and steps of the ego-aligned box gap"),
    ("gap_p5_m", "5th percentile over steps of the per-step min gap"),
    ("gap_ahead_min_m", "min longitudinal gap to an agent in the ego's corridor ahead"),
    ("gap_behind_min_m", "min longitudinal gap to an agent in the ego's corridor behind"),
    ("ttc_min_s", "min gap / radial closing speed over agents and steps"),
    ("ttc_ahead_min_s", "min longitudinal gap / closing speed to an agent in the corridor ahead"),
    ("ttc_behind_min_s", "min longitudinal gap / closing speed of an agent in the corridor behind"),
    ("closing_speed_at_closest_mps", "radial closing speed at the closest approach"),
    ("agents_within_2m", "agents whose gap is ever below 2 m"),
    ("agents_within_5m", "agents whose gap is ever below 5 m"),
    ("agents_within_10m", "agents whose gap is ever below 10 m"),
    ("pedestrians_within_10m", "pedestrians whose gap is ever below 10 m"),
    ("cyclists_within_10m", "cyclists whose gap is ever below 10 m"),
    ("agents_crossing_ahead", "agents seen on both sides (beyond 1 m) of the ego's heading line"),
    ("agents_cutting_in", "agents heading along the ego that move in ahead from beyond 2.5 m"),
    ("agents_valid", "agents valid at some step"),
    ("route_gap_min_m", "min lateral gap between an agent and the route ahead of the ego"),
    ("agents_on_route", "agents ever within path_conflict_m of the route ahead of the ego"),
    ("agents_crossing_route", "agents on the route ahead moving across it faster than 1 m/s"),
    ("agents_crossing_unshielded", "agents crossing the route ahead nearer than any lead agent"),
    ("agents_on_route_while_stopped", "agents on the route ahead while the ego is stopped"),
    ("agents_on_extension", "agents on the route's extension past the ego's logged end"),
    ("pet_min_s", "min time from an agent on the logged path ahead to the ego's arrival there"),
    ("pet_crossing_min_s", "pet_min_s over agents moving across the route"),
    ("ego_stopped_no_lead_s", "time the logged ego is stopped with no lead agent within 20 m"),
)
"""(name, definition) of each feature, in column order; the unit is the name's suffix."""
FEATURE_NAMES: tuple[str, ...] = tuple(name for name, _ in FEATURES)

STOPPED_MPS = 0.5
CROSS_SIDE_M = 1.0
CROSS_SPEED_MPS = 1.0
ROUTE_REACH_M = 5.0
"""Route gaps are computed up to this distance (m) and capped there."""
ROUTE_SPACING_M = 1.0
"""The route features keep one route point per this much arc length (m)."""
CUT_IN_FROM_M = 2.5
CUT_IN_TO_M = 1.0
CORRIDOR_MARGIN_M = 0.5
CHUNK_ELEMENTS = 1 << 22
"""Bound on the entries of one chunk's (point, route point) distance arrays."""
TYPE_NAMES = enum_names(AgentType)


@dataclass(frozen=True)
class LoggedScenes:
    """``S`` logged segments as padded arrays: ``A1`` agent slots (0 = ego), ``K`` sampled steps
    (every ``steps[1] - steps[0]``-th of the segment's ``num_steps``), ``R`` route points.
    Positions are relative to the ego at step 0."""

    segment_id: np.ndarray
    """(S,) str."""
    xy_m: np.ndarray
    """(S, A1, K, 2) float32 positions (0 at invalid steps)."""
    heading_rad: np.ndarray
    """(S, A1, K) float32."""
    vel_mps: np.ndarray
    """(S, A1, K, 2) float32 velocities."""
    valid: np.ndarray
    """(S, A1, K) bool; False for empty slots."""
    agent_type: np.ndarray
    """(S, A1) int8 :class:`AgentType`."""
    size_m: np.ndarray
    """(S, A1, 2) float32 (length, width)."""
    route_xy_m: np.ndarray
    """(S, R, 2) float32 route points (logged path, then the lane extension)."""
    route_valid: np.ndarray
    """(S, R) bool."""
    dt_s: float
    """Length of one segment step, s."""
    steps: np.ndarray
    """(K,) int64: the segment step of each sample, evenly spaced from 0."""
    num_steps: int
    """Steps of the whole segment (the route starts with the ego's ``num_steps`` positions)."""

    @property
    def num_segments(self) -> int:
        return int(self.segment_id.shape[0])

    @property
    def sample_dt_s(self) -> float:
        """Time between two samples, s."""
        return self.dt_s * (int(self.steps[1] - self.steps[0]) if len(self.steps) > 1 else 1)

    def take(self, rows: slice) -> LoggedScenes:
        """The segments ``rows`` (a slice) as their own :class:`LoggedScenes`."""
        return dataclasses.replace(self, **{n: getattr(self, n)[rows] for n in PER_SEGMENT})

    def every(self, stride: int) -> LoggedScenes:
        """Every sample whose segment step is a multiple of ``stride`` (no copy when all are)."""
        keep = self.steps % stride == 0
        if keep.all():
            return self
        return dataclasses.replace(
            self,
            steps=self.steps[keep],
            **{
                n: getattr(self, n)[:, :, keep] for n in ("xy_m", "heading_rad", "vel_mps", "valid")
            },
        )


PER_SEGMENT = (
    "segment_id",
    "xy_m",
    "heading_rad",
    "vel_mps",
    "valid",
    "agent_type",
    "size_m",
    "route_xy_m",
    "route_valid",
)


# ----------------------------------------------------------------------------- math


def _masked(values: np.ndarray, mask: np.ndarray, fill: float) -> np.ndarray:
    return np.where(mask, values, np.float32(fill)).astype(np.float32)


def ego_features(scenes: LoggedScenes) -> dict[str, np.ndarray]:
    """Kinematics of the logged ego (slot 0, valid at every step) -> name: (S,) float32."""
    vel = scenes.vel_mps[:, 0]
    speed = np.hypot(vel[..., 0], vel[..., 1])
    dt = scenes.sample_dt_s
    accel = np.diff(speed, axis=1) / dt
    heading = np.unwrap(scenes.heading_rad[:, 0].astype(np.float64), axis=1)
    yaw_rate = np.abs(np.diff(heading, axis=1)) / dt
    empty = accel.shape[1] == 0
    return {
        "ego_speed_mean_mps": speed.mean(axis=1, dtype=np.float64),
        "ego_speed_max_mps": speed.max(axis=1),
        "ego_speed_min_mps": speed.min(axis=1),
        "ego_stopped_s": (speed < STOPPED_MPS).sum(axis=1) * dt,
        "ego_accel_max_abs_mps2": np.zeros(len(speed)) if empty else np.abs(accel).max(axis=1),
        "ego_decel_max_mps2": np.zeros(len(speed)) if empty else (-accel).max(axis=1).clip(0),
        "ego_yaw_rate_max_abs_radps": np.zeros(len(speed)) if empty else yaw_rate.max(axis=1),
    }


@dataclass(frozen=True)
class Relative:
    """Other agents relative to the ego at the same step; (S, A, K) unless said otherwise."""

    valid: np.ndarray
    """bool: the agent is valid at the step."""
    gap_m: np.ndarray
    """:func:`aligned_box_gap_m`; +inf at invalid steps."""
    closing_mps: np.ndarray
    """Radial closing speed, -d(centre distance)/dt from the relative velocity (0 invalid)."""
    lon_m: np.ndarray
    """Agent centre along the ego heading."""
    lat_m: np.ndarray
    """Agent centre left of the ego heading."""
    lon_gap_m: np.ndarray
    """|lon| minus both half lengths."""
    lon_closing_mps: np.ndarray
    """Rate at which |lon| shrinks."""
    in_corridor: np.ndarray
    """bool: |lat| below both half widths plus a margin."""
    parallel: np.ndarray
    """bool: the agent's heading is within 30 degrees of the ego's (or of its reverse)."""


def aligned_box_gap_m(
    lon_m: np.ndarray, lat_m: np.ndarray, rel_heading_rad: np.ndarray, size_m: np.ndarray
) -> np.ndarray:
    """Gap (m) between the ego box and the ego-aligned bounding box of each agent's box: a lower
    bound of the box distance, exact for aligned boxes, negative (the smaller penetration) when
    they overlap. Agent centres (S, A, K) in the ego frame, relative headings (S, A, K), sizes
    (S, A1, 2) with the ego in slot 0 -> (S, A, K)."""
    length, width = size_m[:, 1:, 0, None], size_m[:, 1:, 1, None]
    cos_r, sin_r = np.abs(np.cos(rel_heading_rad)), np.abs(np.sin(rel_heading_rad))
    gap_x = np.abs(lon_m) - 0.5 * (size_m[:, :1, 0, None] + length * cos_r + width * sin_r)
    gap_y = np.abs(lat_m) - 0.5 * (size_m[:, :1, 1, None] + length * sin_r + width * cos_r)
    apart = (gap_x > 0) & (gap_y > 0)
    return np.where(apart, np.hypot(gap_x, gap_y), np.maximum(gap_x, gap_y)).astype(np.float32)


def relative(scenes: LoggedScenes) -> Relative:
    """Every other agent relative to the ego at every sample."""
    xy, vel = scenes.xy_m, scenes.vel_mps
    valid = scenes.valid[:, 1:]
    rel = xy[:, 1:] - xy[:, :1]
    rel_vel = vel[:, 1:] - vel[:, :1]
    dist = np.hypot(rel[..., 0], rel[..., 1])
    closing = -(rel * rel_vel).sum(-1) / np.maximum(dist, 1e-3)
    heading = scenes.heading_rad
    cos_h, sin_h = np.cos(heading[:, :1]), np.sin(heading[:, :1])
    lon = cos_h * rel[..., 0] + sin_h * rel[..., 1]
    lat = -sin_h * rel[..., 0] + cos_h * rel[..., 1]
    rel_lon_speed = cos_h * rel_vel[..., 0] + sin_h * rel_vel[..., 1]
    rel_heading = heading[:, 1:] - heading[:, :1]
    gap = aligned_box_gap_m(lon, lat, rel_heading, scenes.size_m)
    half_len = 0.5 * (scenes.size_m[:, :1, 0] + scenes.size_m[:, 1:, 0])[..., None]
    half_wid = 0.5 * (scenes.size_m[:, :1, 1] + scenes.size_m[:, 1:, 1])[..., None]
    return Relative(
        valid=valid,
        gap_m=_masked(gap, valid, np.inf),
        closing_mps=_masked(closing, valid, 0.0),
        lon_m=lon.astype(np.float32),
        lat_m=lat.astype(np.float32),
        lon_gap_m=(np.abs(lon) - half_len).astype(np.float32),
        lon_closing_mps=(-np.sign(lon) * rel_lon_speed).astype(np.float32),
        in_corridor=valid & (np.abs(lat) < half_wid + CORRIDOR_MARGIN_M),
        parallel=np.abs(np.sin(rel_heading)) < 0.5,
    )


def time_to_collision_s(gap_m: np.ndarray, closing_mps: np.ndarray, cap_s: float) -> np.ndarray:
    """max(gap, 0) / closing speed where closing, else ``cap_s``; capped at ``cap_s``. Any shape."""
    closing = closing_mps > 1e-3
    ttc = np.maximum(gap_m, 0.0) / np.where(closing, closing_mps, 1.0)
    return np.where(closing & np.isfinite(gap_m), np.minimum(ttc, cap_s), cap_s).astype(np.float32)


def _min_all(values: np.ndarray, cap: float) -> np.ndarray:
    """(S, ...) -> (S,) min over every other axis, capped (empty -> cap)."""
    flat = values.reshape(values.shape[0], -1)
    if flat.shape[1] == 0:
        return np.full(values.shape[0], cap, np.float32)
    return np.minimum(flat.min(axis=1), cap).astype(np.float32)


def gap_features(rel: Relative, cfg: DifficultyConfig) -> dict[str, np.ndarray]:
    """Gaps and times to collision -> name: (S,) float32 (at least one agent slot)."""
    cap_m, cap_s = cfg.gap_cap_m, cfg.ttc_cap_s
    gap = np.minimum(rel.gap_m, cap_m)
    ahead = rel.in_corridor & (rel.lon_m > 0)
    behind = rel.in_corridor & (rel.lon_m < 0)
    lon_gap = np.maximum(rel.lon_gap_m, 0.0)
    ttc = time_to_collision_s(rel.gap_m, rel.closing_mps, cap_s)
    ttc_lon = time_to_collision_s(lon_gap, rel.lon_closing_mps, cap_s)
    flat_gap = gap.reshape(len(gap), -1)
    closest = flat_gap.argmin(axis=1)[:, None]
    at_closest = np.take_along_axis(rel.closing_mps.reshape(len(gap), -1), closest, 1)[:, 0]
    return {
        "gap_min_m": _min_all(gap, cap_m),
        "gap_p5_m": np.percentile(gap.min(axis=1), 5.0, axis=1).astype(np.float32),
        "gap_ahead_min_m": _min_all(np.where(ahead, lon_gap, cap_m), cap_m),
        "gap_behind_min_m": _min_all(np.where(behind, lon_gap, cap_m), cap_m),
        "ttc_min_s": _min_all(ttc, cap_s),
        "ttc_ahead_min_s": _min_all(np.where(ahead, ttc_lon, cap_s), cap_s),
        "ttc_behind_min_s": _min_all(np.where(behind, ttc_lon, cap_s), cap_s),
        "closing_speed_at_closest_mps": np.where(
            flat_gap.min(axis=1) < cap_m, at_closest, 0.0
        ).astype(np.float32),
    }


def count_features(
    rel: Relative, agent_type: np.ndarray, cfg: DifficultyConfig
) -> dict[str, np.ndarray]:
    """Counts of agents near, crossing and cutting in -> name: (S,) float32.

    ``agent_type`` (S, A) of the other agents."""
    min_gap = rel.gap_m.min(axis=2)
    window = rel.valid & (rel.lon_m > 0) & (rel.lon_m < cfg.ahead_m)
    left = (window & (rel.lat_m > CROSS_SIDE_M)).any(axis=2)
    right = (window & (rel.lat_m < -CROSS_SIDE_M)).any(axis=2)
    outside = window & (np.abs(rel.lat_m) > CUT_IN_FROM_M)
    was_outside = np.maximum.accumulate(outside, axis=2)
    inside = window & rel.parallel & (np.abs(rel.lat_m) < CUT_IN_TO_M)
    cut_in = (inside[..., 1:] & was_outside[..., :-1]).any(axis=2)
    near10 = np.asarray(min_gap < 10.0)

    def count(flag: np.ndarray | np.bool_) -> np.ndarray:
        return np.asarray(flag).sum(axis=1).astype(np.float32)

    return {
        "agents_within_2m": count(min_gap < 2.0),
        "agents_within_5m": count(min_gap < 5.0),
        "agents_within_10m": count(near10),
        "pedestrians_within_10m": count(np.logical_and(near10, agent_type == AgentType.PEDESTRIAN)),
        "cyclists_within_10m": count(np.logical_and(near10, agent_type == AgentType.CYCLIST)),
        "agents_crossing_ahead": count(left & right),
        "agents_cutting_in": count(cut_in),
        "agents_valid": count(rel.valid.any(axis=2)),
    }


@dataclass(frozen=True)
class ThinRoute:
    """A route kept at one point per ``spacing_m`` bucket of arc length (a stopped ego's repeated
    positions become one point); ``R`` kept points per segment."""

    xy_m: np.ndarray
    """(S, R, 2) float32 kept points."""
    first: np.ndarray
    """(S, R) int64: index in the full route of each kept point."""
    last: np.ndarray
    """(S, R) int64: last full-route index the kept point stands for (up to the next one)."""
    valid: np.ndarray
    """(S, R) bool."""
    tangent: np.ndarray
    """(S, R, 2) float32 unit direction of the route: towards the kept point two ahead (at least
    one spacing away), at the end from the one two behind; zero for a single point."""
    full_arc_m: np.ndarray
    """(S, R0) arc length of every point of the full route from its start."""


def thin_route(route_xy: np.ndarray, route_valid: np.ndarray, spacing_m: float) -> ThinRoute:
    """Full routes (S, R0, 2) with (S, R0) valid (a valid prefix) -> :class:`ThinRoute`: the
    first point of each ``spacing_m`` bucket of arc length."""
    n_s, n_r0 = route_valid.shape
    step = np.zeros((n_s, n_r0))
    step[:, 1:] = np.hypot(*np.moveaxis(route_xy[:, 1:] - route_xy[:, :-1], -1, 0))
    full_arc = np.cumsum(np.where(route_valid, step, 0.0), axis=1)
    bucket = np.floor(full_arc / spacing_m)
    keep = route_valid.copy()
    keep[:, 1:] &= bucket[:, 1:] != bucket[:, :-1]
    rank = np.cumsum(keep, axis=1) - 1
    n_kept = keep.sum(axis=1)
    width = max(int(n_kept.max()) if n_s else 0, 1)
    seg, col = np.nonzero(keep)
    xy = np.zeros((n_s, width, 2), np.float32)
    first = np.zeros((n_s, width), np.int64)
    xy[seg, rank[seg, col]] = route_xy[seg, col]
    first[seg, rank[seg, col]] = col
    j = np.arange(width)[None, :]
    valid = j < n_kept[:, None]
    last = np.where(valid, route_valid.sum(axis=1)[:, None] - 1, -1)
    last[:, :-1] = np.where(valid[:, 1:], first[:, 1:] - 1, last[:, :-1])
    end = np.maximum(n_kept[:, None] - 1, 0)
    ahead = np.minimum(j + 2, end)
    base = np.where(ahead > j, j, np.maximum(np.minimum(j, end) - 2, 0))
    tip = np.where(ahead > j, ahead, np.minimum(j, end))
    direction = np.take_along_axis(xy, tip[..., None], 1)
    direction -= np.take_along_axis(xy, base[..., None], 1)
    norm = np.hypot(direction[..., 0], direction[..., 1])[..., None]
    tangent = np.where(norm > 1e-6, direction / np.maximum(norm, 1e-6), 0.0).astype(np.float32)
    return ThinRoute(xy, first, last, valid, tangent, full_arc)


def nearest_route_points(
    points: np.ndarray, valid: np.ndarray, steps: np.ndarray, route: ThinRoute, reach_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Each valid point's nearest route point ahead of the ego at the point's step.

    Points (S, A, K, 2) with (S, A, K) valid at full-rate steps ``steps`` (K,) -> distance
    (S, A, K; +inf when invalid, when no route point stands for a step at or after the point's,
    or when the point is more than ``reach_m`` outside the bounding box of the route) and the
    kept route point (S, A, K; -1 with +inf). Only the points near the route are compared with
    it, in chunks of about :data:`CHUNK_ELEMENTS` pairs."""
    n_s, n_a, n_k, _ = points.shape
    dist = np.full((n_s, n_a, n_k), np.inf, np.float32)
    index = np.full((n_s, n_a, n_k), -1, np.int64)
    big = np.float32(1e9)
    lo = np.where(route.valid[..., None], route.xy_m, big).min(axis=1) - reach_m  # (S, 2)
    hi = np.where(route.valid[..., None], route.xy_m, -big).max(axis=1) + reach_m
    near = valid & ((points >= lo[:, None, None]) & (points <= hi[:, None, None])).all(-1)
    seg, agent, step = np.nonzero(near)
    rx, ry = route.xy_m[..., 0], route.xy_m[..., 1]
    usable = np.where(route.valid, route.last, -1).astype(np.int32)
    at = steps.astype(np.int32)
    chunk = max(1, CHUNK_ELEMENTS // route.valid.shape[1])
    for start in range(0, len(seg), chunk):
        s, a, k = (x[start : start + chunk] for x in (seg, agent, step))
        p = points[s, a, k]
        d2 = rx[s]  # (M, R) squared distances, in place
        d2 -= p[:, :1]
        d2 *= d2
        dy = ry[s]
        dy -= p[:, 1:]
        dy *= dy
        d2 += dy
        np.putmask(d2, usable[s] < at[k][:, None], np.inf)
        best = d2.argmin(axis=1)
        found = d2[np.arange(len(best)), best]
        dist[s, a, k] = np.sqrt(found)
        index[s, a, k] = np.where(np.isfinite(found), best, -1)
    return dist, index


@dataclass(frozen=True)
class RouteConflicts:
    """Other agents against the route ahead of the ego; (S, A, K) each."""

    gap_m: np.ndarray
    """Distance to the nearest route point ahead minus half of both widths (+inf if none)."""
    conflict: np.ndarray
    """bool: ``gap_m`` below ``path_conflict_m`` (the agent is on the route ahead)."""
    crossing: np.ndarray
    """bool: on the route ahead and moving across it faster than 1 m/s."""
    first: np.ndarray
    """Full-route index of the nearest route point (the ego's step there when below K)."""
    ahead_m: np.ndarray
    """Arc length along the route from the ego to that point."""


def route_conflicts(scenes: LoggedScenes, cfg: DifficultyConfig) -> RouteConflicts:
    """Each agent's nearest route point ahead of the ego at every sample."""
    valid, points, steps = scenes.valid[:, 1:], scenes.xy_m[:, 1:], scenes.steps
    route = thin_route(scenes.route_xy_m, scenes.route_valid, ROUTE_SPACING_M)
    dist, kept = nearest_route_points(points, valid, steps, route, ROUTE_REACH_M)
    flat = kept.clip(min=0).reshape(len(kept), -1)
    first = np.take_along_axis(route.first, flat, 1).reshape(kept.shape)
    tangent = np.take_along_axis(route.tangent, flat[..., None], 1)
    pad = 0.5 * (scenes.size_m[:, :1, 1] + scenes.size_m[:, 1:, 1])[..., None]
    gap = np.where(valid, dist - pad, np.inf)
    conflict = gap < cfg.path_conflict_m
    vel = scenes.vel_mps[:, 1:].reshape(len(kept), -1, 2)
    across = np.abs(vel[..., 0] * tangent[..., 1] - vel[..., 1] * tangent[..., 0])
    arc = route.full_arc_m
    ego_arc = arc[:, np.minimum(steps, arc.shape[1] - 1)] if arc.shape[1] else np.zeros((1, 1))
    agent_arc = np.take_along_axis(arc, first.reshape(len(first), -1), 1) if arc.shape[1] else 0.0
    return RouteConflicts(
        gap_m=gap.astype(np.float32),
        conflict=conflict,
        crossing=conflict & (across.reshape(conflict.shape) > CROSS_SPEED_MPS),
        first=first,
        ahead_m=(np.reshape(agent_arc, first.shape) - ego_arc[:, None, :]).astype(np.float32),
    )


def lead_distance_m(rel: Relative, ahead_m: float) -> np.ndarray:
    """(S, K) distance along the ego heading to the nearest agent centre in the corridor ahead
    that heads along the ego's axis (a lead vehicle), +inf beyond ``ahead_m`` or with none."""
    lead = rel.in_corridor & rel.parallel & (rel.lon_m > 0) & (rel.lon_m < ahead_m)
    lon = np.where(lead, rel.lon_m, np.inf)
    return lon.min(axis=1)


def path_features(
    scenes: LoggedScenes, cfg: DifficultyConfig, lead_m: np.ndarray
) -> dict[str, np.ndarray]:
    """Conflicts with the route ahead of the ego (its logged path from the current step on, then
    the route's extension past the logged end), post-encroachment times on the logged path, and
    what the ego waits for; ``lead_m`` (S, K) from :func:`lead_distance_m` -> name: (S,)."""
    cap_s, n_k, steps = cfg.ttc_cap_s, scenes.num_steps, scenes.steps
    c = route_conflicts(scenes, cfg)
    ego_speed = np.hypot(scenes.vel_mps[:, 0, :, 0], scenes.vel_mps[:, 0, :, 1])
    stopped = ego_speed < STOPPED_MPS
    on_path = c.conflict & (c.first < n_k)
    lag_s = np.minimum(np.maximum(c.first - steps, 0) * scenes.dt_s, cap_s)  # to the ego's arrival
    unshielded = c.crossing & (c.ahead_m < lead_m[:, None, :])

    def agents(flag: np.ndarray) -> np.ndarray:
        return flag.any(axis=2).sum(axis=1).astype(np.float32)

    return {
        "route_gap_min_m": _min_all(c.gap_m, ROUTE_REACH_M),
        "agents_on_route": agents(c.conflict),
        "agents_crossing_route": agents(c.crossing),
        "agents_crossing_unshielded": agents(unshielded),
        "agents_on_route_while_stopped": agents(c.conflict & stopped[:, None, :]),
        "agents_on_extension": agents(c.conflict & (c.first >= n_k)),
        "pet_min_s": _min_all(np.where(on_path, lag_s, cap_s), cap_s),
        "pet_crossing_min_s": _min_all(np.where(on_path & c.crossing, lag_s, cap_s), cap_s),
        "ego_stopped_no_lead_s": (
            (stopped & ~np.isfinite(lead_m)).sum(axis=1) * scenes.sample_dt_s
        ).astype(np.float32),
    }


def compute_features(scenes: LoggedScenes, cfg: DifficultyConfig | None = None) -> np.ndarray:
    """Logged scenes -> (S, F) float32 features, columns as :data:`FEATURE_NAMES`, from the
    samples at every ``cfg.time_stride``-th segment step (:meth:`LoggedScenes.every`).

    Works in chunks of segments so that the (segment, agent, step) arrays stay near a quarter of
    :data:`CHUNK_ELEMENTS` entries (the route distances chunk on their own)."""
    cfg = cfg or DifficultyConfig()
    scenes = scenes.every(cfg.time_stride)
    n_a, n_k = max(scenes.xy_m.shape[1] - 1, 1), max(scenes.xy_m.shape[2], 1)
    chunk = max(1, CHUNK_ELEMENTS // (n_a * n_k * 4))
    parts = [
        _chunk_features(scenes.take(slice(i, i + chunk)), cfg)
        for i in range(0, scenes.num_segments, chunk)
    ]
    if not parts:
        return np.zeros((0, len(FEATURE_NAMES)), np.float32)
    return np.concatenate(parts)


def _with_agent_slot(scenes: LoggedScenes) -> LoggedScenes:
    """Add one never-valid agent slot when the scenes have only the ego (so every reduction over
    agents has something to reduce)."""
    if scenes.xy_m.shape[1] > 1:
        return scenes
    pad = {
        n: np.concatenate([getattr(scenes, n), np.zeros_like(getattr(scenes, n))], axis=1)
        for n in ("xy_m", "heading_rad", "vel_mps", "valid", "agent_type", "size_m")
    }
    return dataclasses.replace(scenes, **pad)  # type: ignore[arg-type]


def _chunk_features(scenes: LoggedScenes, cfg: DifficultyConfig) -> np.ndarray:
    scenes = _with_agent_slot(scenes)
    rel = relative(scenes)
    values = {
        **ego_features(scenes),
        **gap_features(rel, cfg),
        **count_features(rel, scenes.agent_type[:, 1:], cfg),
        **path_features(scenes, cfg, lead_distance_m(rel, cfg.ahead_m)),
    }
    return np.stack([np.asarray(values[n], np.float32) for n in FEATURE_NAMES], axis=1)


__all__ = [
    "FEATURES",
    "FEATURE_NAMES",
    "LoggedScenes",
    "Relative",
    "compute_features",
    "count_features",
    "ego_features",
    "gap_features",
    "lead_distance_m",
    "path_features",
    "route_conflicts",
    "relative",
    "time_to_collision_s",
]
