"""Rendering: internal carriageway-frame states -> observations at the output timestamps.

* World states (position, velocity, heading) at the internal steps, per column group (movers,
  pedestrians, parked cars), each on its own internal grid.
* Visibility on the internal grid (sensor range around the ego, with 5 m hysteresis), so track
  boundaries do not depend on the output rate; every visible run of an agent is its own track.
* Output samples between internal steps ``j`` and ``j + 1`` by cubic Hermite interpolation of
  positions with velocities, heading interpolated unwrapped; then sensor noise on its own stream.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bcsac.geometry import unwrap_grouped, wrap_angle
from bcsac.schema import AgentType, RawTracks
from bcsac.synth.sim import Recording
from bcsac.synth.world import World

__all__ = ["Noise", "Group", "TrackIndex", "render_tracks", "groups"]

_HYSTERESIS_M = 5.0
_PREFIX = {
    int(AgentType.VEHICLE): "veh",
    int(AgentType.PEDESTRIAN): "ped",
    int(AgentType.CYCLIST): "cyc",
    int(AgentType.OTHER): "obj",
}


@dataclass(frozen=True)
class Noise:
    """Sensor noise stds and their random stream."""

    position_m: float
    heading_rad: float
    velocity_mps: float
    rng: np.random.Generator


@dataclass(frozen=True)
class Group:
    """World-frame states of columns sharing one internal grid: (R, S) each, uid -1 where free."""

    dt_s: float
    uid: np.ndarray
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    heading: np.ndarray


def _frame_states(
    world: World,
    uid: np.ndarray,
    cw: np.ndarray,
    s: np.ndarray,
    d: np.ndarray,
    along: np.ndarray,
    lat: np.ndarray,
    extra: np.ndarray,
    slope: bool,
    dt_s: float,
) -> Group:
    """States of ``(cw, s, d)`` moving at ``ds/dt = along``, ``dd/dt = lat``, evaluated only where
    ``uid >= 0``; ``extra`` is the heading relative to the tangent, or (``slope``) the slope
    ``dd/ds`` of a vehicle whose heading follows its motion."""
    on = uid >= 0
    x0, y0, h, kappa = world.curves.frame(cw[on].astype(np.int64), s[on])
    sin, cos = np.sin(h), np.cos(h)
    dd = d[on]
    stretch = 1.0 + kappa * dd
    vt, vl = along[on] * stretch, lat[on]
    out = [np.zeros(uid.shape) for _ in range(5)]
    out[0][on], out[1][on] = x0 + dd * sin, y0 - dd * cos
    out[2][on], out[3][on] = vt * cos + vl * sin, vt * sin - vl * cos
    rel = extra[on]
    out[4][on] = h + (np.arctan2(-rel, stretch) if slope else rel)
    return Group(dt_s, uid, *out)


def groups(world: World, rec: Recording) -> list[Group]:
    """Movers (ego in column 0), pedestrians and parked cars."""
    movers = _frame_states(
        world,
        rec.mover_uid,
        rec.mover_cw,
        rec.mover_s,
        rec.mover_d,
        rec.mover_v,
        rec.mover_slope * rec.mover_v,
        rec.mover_slope,
        True,
        rec.dt_s,
    )
    peds = _frame_states(
        world,
        rec.ped_uid,
        rec.ped_cw,
        rec.ped_s,
        rec.ped_d,
        rec.ped_s_dot,
        rec.ped_d_dot,
        rec.ped_heading_rel,
        False,
        rec.ped_dt_s,
    )
    pk = rec.parked
    k, r = len(pk.uid), rec.mover_uid.shape[0]
    x, y, h, _ = world.curves.frame(pk.cw, pk.s_m)
    x, y = x + pk.d_m * np.sin(h), y - pk.d_m * np.cos(h)
    view = lambda a: np.broadcast_to(a, (r, k))  # noqa: E731
    zeros = view(np.zeros(k))
    parked = Group(rec.dt_s, view(pk.uid.astype(np.int32)), view(x), view(y), zeros, zeros, view(h))
    return [movers, peds, parked]


def visibility(g: Group, ego_xy: np.ndarray, range_m: float) -> np.ndarray:
    """(R, S) bool: within ``range_m`` of the ego ((R, 2) on this grid); lost beyond range + 5."""
    dist = np.hypot(g.x - ego_xy[:, :1], g.y - ego_xy[:, 1:])
    event = np.where(dist < range_m, 1, np.where(dist > range_m + _HYSTERESIS_M, 0, -1))
    new = np.ones(g.uid.shape, bool)
    new[1:] = g.uid[1:] != g.uid[:-1]
    event = np.where((new & (event < 0)) | (g.uid < 0), 0, event)
    rows = np.arange(event.shape[0])[:, None]
    last = np.maximum.accumulate(np.where(event >= 0, rows, 0), axis=0)
    return np.take_along_axis(event, last, axis=0) == 1


@dataclass(frozen=True)
class TrackIndex:
    """Visible runs (U,): uid, run number within the uid, first and last visible time (log s)."""

    uid: np.ndarray
    number: np.ndarray
    first_s: np.ndarray
    last_s: np.ndarray


def _runs(g: Group, vis: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Runs of contiguous visible cells: ((R, S) run of each cell or -1, (U,) uid, first, last)."""
    r, s = vis.shape
    prev = np.zeros_like(vis)
    prev[1:] = vis[:-1] & (g.uid[1:] == g.uid[:-1])
    start = (vis & ~prev).T.ravel()
    on = vis.T.ravel()
    run_flat = np.cumsum(start) - 1
    cell_run = np.where(on, run_flat, -1).reshape(s, r).T
    steps = np.tile(np.arange(r), s)
    n_runs = int(start.sum())
    first = np.full(n_runs, r, np.int64)
    last = np.zeros(n_runs, np.int64)
    np.minimum.at(first, run_flat[on], steps[on])
    np.maximum.at(last, run_flat[on], steps[on])
    uid = np.asarray(g.uid).T.ravel()[start].astype(np.int64)
    return cell_run, uid, first * g.dt_s, last * g.dt_s


def _number_runs(uid: np.ndarray, first_s: np.ndarray) -> np.ndarray:
    """Run number of each run within its uid, in time order."""
    order = np.lexsort((first_s, uid))
    same = np.zeros(len(uid), bool)
    same[1:] = uid[order][1:] == uid[order][:-1]
    grp = np.cumsum(~same) - 1
    number = np.zeros(len(uid), np.int64)
    number[order] = np.arange(len(uid)) - np.flatnonzero(~same)[grp]
    return number


def _hermite(
    p0: np.ndarray, v0: np.ndarray, p1: np.ndarray, v1: np.ndarray, u: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Cubic Hermite position and velocity at fraction ``u`` of a step of length ``dt``."""
    u2, u3 = u * u, u * u * u
    pos = (
        (2 * u3 - 3 * u2 + 1) * p0
        + (u3 - 2 * u2 + u) * dt * v0
        + (3 * u2 - 2 * u3) * p1
        + (u3 - u2) * dt * v1
    )
    vel = (
        ((6 * u2 - 6 * u) * p0 + (6 * u - 6 * u2) * p1) / dt
        + (3 * u2 - 4 * u + 1) * v0
        + (3 * u2 - 2 * u) * v1
    )
    return pos, vel


def _samples(g: Group, cell_run: np.ndarray, t_s: np.ndarray) -> list[np.ndarray]:
    """Interpolated observations of one group: (N,) run, frame, x, y, heading, vx, vy."""
    pos = t_s / g.dt_s
    j = np.clip(np.floor(pos).astype(np.int64), 0, g.uid.shape[0] - 2)
    u = pos - j
    run0, run1 = cell_run[j], cell_run[j + 1]
    k, col = np.nonzero((run0 >= 0) & (run0 == run1))
    j0, j1, uu = j[k], j[k] + 1, u[k]
    x, vx = _hermite(g.x[j0, col], g.vx[j0, col], g.x[j1, col], g.vx[j1, col], uu, g.dt_s)
    y, vy = _hermite(g.y[j0, col], g.vy[j0, col], g.y[j1, col], g.vy[j1, col], uu, g.dt_s)
    h0 = g.heading[j0, col]
    dh = wrap_angle(g.heading[j1, col] - h0)
    return [run0[k, col], k, x, y, h0 + uu * dh, vx, vy]


def _track_names(kinds: np.ndarray, uid: np.ndarray, number: np.ndarray) -> np.ndarray:
    """Track ids: ``ego``, ``veh-00012``, ``ped-00340.1`` (second visible run), ..."""
    names = []
    for u, num in zip(uid.tolist(), number.tolist(), strict=True):
        base = "ego" if u == 0 else f"{_PREFIX[int(kinds[u])]}-{u:05d}"
        names.append(base if num == 0 else f"{base}.{num}")
    return np.asarray(names, dtype=str)


def _observe(
    world: World,
    rec: Recording,
    t_s: np.ndarray,
    range_m: float,
) -> tuple[TrackIndex, list[np.ndarray]]:
    """All runs and all interpolated observations (run ids global over the groups)."""
    gs = groups(world, rec)
    ego_xy = np.stack([gs[0].x[:, 0], gs[0].y[:, 0]], axis=1)
    parts, uids, firsts, lasts, offset = [], [], [], [], 0
    for g in gs:
        stride = int(round(g.dt_s / rec.dt_s))
        grid_ego = ego_xy[::stride][: g.uid.shape[0]]
        cell_run, uid, first, last = _runs(g, visibility(g, grid_ego, range_m))
        obs = _samples(g, cell_run, t_s)
        obs[0] = obs[0] + offset
        parts.append(obs)
        uids.append(uid)
        firsts.append(first)
        lasts.append(last)
        offset += len(uid)
    uid, first = np.concatenate(uids), np.concatenate(firsts)
    tix = TrackIndex(
        uid=uid, number=_number_runs(uid, first), first_s=first, last_s=np.concatenate(lasts)
    )
    return tix, [np.concatenate([p[i] for p in parts]) for i in range(7)]


def render_tracks(
    world: World, rec: Recording, t_s: np.ndarray, t0_ns: int, range_m: float, noise: Noise
) -> tuple[RawTracks, TrackIndex, np.ndarray]:
    """Observations of every visible agent at the (K,) output times ``t_s`` (log seconds).

    Returns the tracks, the run index and (T,) the run of each track.
    """
    tix, (run, k, x, y, h, vx, vy) = _observe(world, rec, t_s, range_m)
    used = np.flatnonzero(np.bincount(run, minlength=len(tix.uid)) >= 2)
    used = used[np.lexsort((tix.number[used], tix.uid[used]))]
    track_of_run = np.full(len(tix.uid), -1, np.int64)
    track_of_run[used] = np.arange(len(used))
    track = track_of_run[run]
    keep = np.flatnonzero(track >= 0)
    keep = keep[np.lexsort((k[keep], track[keep]))]
    track, k, x, y, h, vx, vy = (a[keep] for a in (track, k, x, y, h, vx, vy))
    h = unwrap_grouped(h, track)
    n, g = len(track), noise.rng
    x, y = x + g.normal(0, noise.position_m, n), y + g.normal(0, noise.position_m, n)
    h = h + g.normal(0, noise.heading_rad, n)
    vx, vy = vx + g.normal(0, noise.velocity_mps, n), vy + g.normal(0, noise.velocity_mps, n)
    reg, uids = rec.registry, tix.uid[used]
    kinds = np.asarray(reg.kind, dtype=np.int8)
    tracks = RawTracks(
        track_id=_track_names(kinds, uids, tix.number[used]),
        track_type=kinds[uids],
        is_ego=uids == 0,
        length_m=np.asarray(reg.length_m, dtype=np.float32)[uids],
        width_m=np.asarray(reg.width_m, dtype=np.float32)[uids],
        size_default=np.zeros(len(uids), bool),
        track_index=track.astype(np.int32),
        time_ns=t0_ns + np.round(t_s[k] * 1e9).astype(np.int64),
        x_m=x,
        y_m=y,
        heading_rad=h,
        vx_mps=vx,
        vy_mps=vy,
    )
    return tracks, tix, used
