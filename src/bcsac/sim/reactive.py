"""Reactive other agents (``SimConfig.agents = "idm"``): every agent replays its log until the
log would drive it into the simulated ego, then follows its logged path with IDM speed control
behind the ego. docs/simulator.md ("Reactive agents") gives the same rule with its reasons.

The rule, per agent, all agents of all B segments at once ((B, A) tensors):

- **Path.** The agent's logged box centres over the K steps (an invalid step takes the nearest
  valid centre before it, else after it), a polyline parameterised by arc length; ``s_log(t)``
  is the arc length of step t's centre. ``v_log(t)`` = |logged velocity at t|.
- **State.** Arc length ``s_m``, ``speed_mps``, ``reactive``. A non-reactive agent *is* its log:
  ``s = s_log(t)``, ``speed = v_log(t)``, and its pose at t is the logged one, bit for bit.
- **The ego on the path**, from the ego state at t (as the policy saw it): among the agent's
  logged centres with arc lengths in ``(s, s + lookahead_m]`` the one nearest to the ego box
  centre is found; of the two path segments at it, the nearer one whose projection lies in that
  window gives the ego's arc length ``s_e``, its distance ``d`` from the path and the path's
  heading ``h`` there (the logged headings interpolated, not the segment's direction: a
  standing agent's centres jitter). With ``r`` = ego heading - h and (l, w) the ego's half
  length and width, the ego reaches ``e_along = l |cos r| + w |sin r|`` along the path and
  ``e_across = l |sin r| + w |cos r|`` across it. The ego is **in the agent's corridor** when
  ``d < agent half width + e_across + margin_m``. Then ``gap_m = s_e - s - agent half length -
  e_along`` (bumper to bumper along the path) and ``lead_speed_mps = ego speed * cos r``.
  Only agents valid at t, whose centre is within ``lookahead_m`` + both half diagonals +
  ``margin_m`` of the ego's and at most half their length + the ego's half diagonal ahead of
  the ego's centre along their heading, are looked at (:meth:`ReactiveAgents._near`).
- **Trigger** (a non-reactive agent with the ego in its corridor): its log would drive it into
  the ego, the ego keeping its speed along the path: for some j in 1 .. H (H = ``horizon_s`` /
  dt steps, not past the log's end), ``gap_m + lead_speed_mps * j dt - (s_log(t + j) - s_log(t))
  < trigger_gap_m``. Once triggered an agent stays reactive (until ``reset``).
- **Reactive step t -> t + 1.** ``accel = idm_accel(speed, lead_speed, max(gap, 0.1 m),
  max(v_log(t), min_desired_speed_mps))`` (:func:`bcsac.dynamics.idm_accel`, the ``idm``
  policy's IDM and parameters; no ego in the corridor: the free-road term), at least
  ``-max_brake_mps2`` and at least ``-speed / dt`` (it stops, never reverses);
  ``s += (speed + accel dt / 2) dt``, ``speed += accel dt``. It never gets ahead of its log:
  ``s <= s_log(t + 1)``, and where that binds ``speed <= v_log(t + 1)``.
- **Reactive pose.** The path's point at arc length s (linear between the two logged centres
  around it: the agent never leaves its logged path), the logged heading interpolated there (by
  the wrapped difference), velocity = speed * (cos, sin) of that heading.
- An agent exists where its log's valid mask says; its size and type are the log's.

Agents react to the ego only, not to each other (two agents may overlap; no metric counts that).
Why this trigger and not an IDM deceleration threshold: docs/simulator.md.
:class:`ReactiveAgents` holds the state and a copy of the scene whose agent tensors it overwrites
step by step; :class:`bcsac.sim.env.Simulator` wires it in.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import torch

from bcsac.dynamics import IdmParams, idm_accel
from bcsac.sim.scene import Scene

__all__ = [
    "AgentStep",
    "LoggedPaths",
    "ReactiveAgents",
    "ReactiveParams",
    "ego_on_paths",
    "own_agents",
]

MIN_IDM_GAP_M = 0.1
"""The IDM sees at least this gap (as the ``idm`` policy): an ego already in contact asks for the
strongest braking, not a division by zero."""
MIN_SEGMENT_M = 1e-3
"""Path segments shorter than this count as this long when divided by (a standing agent)."""


@dataclass(frozen=True)
class ReactiveParams:
    """The constants of the rule in the module docstring."""

    lookahead_m: float = 60.0
    """The ego is looked for along this much of the path ahead of the agent."""
    margin_m: float = 0.5
    """Lateral margin of the corridor, beyond the agent's half width and the ego's half extent."""
    horizon_s: float = 3.0
    """How far ahead the log is checked against the ego (trigger)."""
    trigger_gap_m: float = 1.0
    """The log "drives into the ego" when it would leave a smaller gap than this (the default
    near-miss distance)."""
    max_brake_mps2: float = 8.0
    """Strongest braking of a reactive agent (the ego's own bound, ``SimConfig.min_accel_mps2``)."""
    min_desired_speed_mps: float = 1.0
    """The IDM's desired speed is the logged speed, at least this (so an agent held up behind
    the ego where its log stood still creeps on to its logged position)."""
    idm: IdmParams = field(default_factory=IdmParams)
    """a, b, T, s0: the ``idm`` policy's defaults."""


def _wrap(angle_rad: torch.Tensor) -> torch.Tensor:
    return torch.remainder(angle_rad + math.pi, 2 * math.pi) - math.pi


@dataclass(frozen=True)
class LoggedPaths:
    """Every agent's logged path, parameterised by arc length (built once per scene). Per-step
    tables are (B * A, K), per-segment ones (B * A, K - 1): row ``b * A + a``, structure of
    arrays (x and y apart: small last axes are slow in CPU torch)."""

    x: torch.Tensor
    """Logged centres, invalid steps filled (the nearest valid step before, else after)."""
    y: torch.Tensor
    heading: torch.Tensor
    """Logged headings, filled the same way."""
    s_m: torch.Tensor
    """Arc length of each step's centre from step 0's."""
    dx: torch.Tensor
    """Segment k: from step k's centre to step k + 1's."""
    dy: torch.Tensor
    length_m: torch.Tensor
    inv_len2: torch.Tensor
    """1 / length^2 (segments shorter than MIN_SEGMENT_M count as that long)."""
    num_agents: int
    xys: torch.Tensor
    """(3, B * A, K): x, y and s_m in one table (they are views of it)."""

    @classmethod
    def build(cls, scene: Scene) -> LoggedPaths:
        valid = scene.agent_valid
        n_b, n_a, n_k = valid.shape
        steps = torch.arange(n_k, device=valid.device)
        last = torch.where(valid, steps, -1).cummax(dim=2).values  # latest valid step <= k
        first = valid.to(torch.int8).argmax(dim=2, keepdim=True).expand_as(last)
        k = torch.where(last >= 0, last, first).reshape(-1, n_k)
        x, y = (scene.agent_xy[..., i].reshape(-1, n_k).gather(1, k) for i in (0, 1))
        dx, dy = x.diff(dim=1), y.diff(dim=1)
        length = (dx * dx + dy * dy).sqrt()
        s_m = torch.cat([torch.zeros_like(x[:, :1]), length.cumsum(dim=1)], dim=1)
        heading = scene.agent_heading.reshape(-1, n_k).gather(1, k)
        inv_len2 = 1.0 / length.clamp_min(MIN_SEGMENT_M) ** 2
        xys = torch.stack([x, y, s_m])
        return cls(xys[0], xys[1], heading, xys[2], dx, dy, length, inv_len2, n_a, xys)

    def pose_at(self, s_m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The path at arc lengths ``s_m`` (B, A): centre (B, A, 2) (linear between the two
        logged centres around it) and heading (B, A) (the logged headings interpolated by the
        wrapped difference)."""
        n_k = self.s_m.shape[1]
        k = torch.searchsorted(self.s_m, s_m.reshape(-1, 1), right=True)
        k = (k - 1).clamp(0, n_k - 2)  # (B * A, 1)
        frac = (s_m.reshape(-1, 1) - self.s_m.gather(1, k)) / self.length_m.gather(1, k)
        frac = torch.nan_to_num(frac, nan=0.0).clamp(0.0, 1.0)  # 0 / 0: a standing agent
        x = self.x.gather(1, k) + frac * self.dx.gather(1, k)
        y = self.y.gather(1, k) + frac * self.dy.gather(1, k)
        h0 = self.heading.gather(1, k)
        heading = h0 + frac * _wrap(self.heading.gather(1, k + 1) - h0)
        return torch.cat([x, y], 1).view(s_m.shape + (2,)), heading.view(s_m.shape)


def ego_on_paths(
    paths: LoggedPaths,
    s_m: torch.Tensor,
    near: torch.Tensor,
    ego: torch.Tensor,
    ego_size: torch.Tensor,
    agent_size: torch.Tensor,
    params: ReactiveParams,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where the ego is on the paths ahead of agents at arc lengths ``s_m`` (B, A) (module
    docstring, "The ego on the path"), for the N pairs where ``near`` (B, A) holds; ego states
    (B, 4) and sizes (B, 2), agent sizes (B, A, 2). Returns their rows ``b * A + a`` (N,),
    ``gap_m`` (N,) (+inf where the ego is not in the corridor) and ``lead_speed_mps`` (N,) (0
    there). The projection is onto the two segments around the path's logged centre nearest to
    the ego among those in the look-ahead window (the centres are one step apart)."""
    rows = near.view(-1).nonzero()[:, 0]
    b = rows // paths.num_agents
    s_now = s_m.view(-1, 1).index_select(0, rows)
    k = _nearest_ahead(paths, rows, s_now, ego[b], params.lookahead_m)
    s_foot, dist2, h = _project(paths, rows, k, s_now, ego[b], params.lookahead_m)
    rel_h = ego[b, 2] - h
    cos_r, sin_r = rel_h.cos().abs(), rel_h.sin().abs()
    half_l, half_w = 0.5 * ego_size[b, 0], 0.5 * ego_size[b, 1]
    size = agent_size.view(-1, 2).index_select(0, rows)
    inside = dist2.sqrt() < 0.5 * size[:, 1] + half_l * sin_r + half_w * cos_r + params.margin_m
    gap = s_foot - s_now[:, 0] - 0.5 * size[:, 0] - (half_l * cos_r + half_w * sin_r)
    lead = torch.where(inside, ego[b, 3] * rel_h.cos(), 0.0)
    return rows, torch.where(inside, gap, torch.inf), lead


def _nearest_ahead(
    paths: LoggedPaths, rows: torch.Tensor, s_now: torch.Tensor, ego: torch.Tensor, ahead_m: float
) -> torch.Tensor:
    """(N,) the step of the logged centre nearest to each ego (N, >=2) among the path rows'
    centres with arc lengths in (s_now, s_now + ahead_m] (N, 1) (any where none is). Only the
    steps from the earliest current position on are searched."""
    n_k = paths.s_m.shape[1]
    x, y, s_rows = paths.xys.index_select(1, rows)  # (N, K) each
    first = torch.searchsorted(s_rows, s_now, right=True)  # the first centre past s_now
    lo = min(max(int(first.min()) - 1, 0), n_k - 2) if rows.numel() else 0
    s_path = s_rows[:, lo:]
    dx, dy = x[:, lo:] - ego[:, :1], y[:, lo:] - ego[:, 1:2]
    window = (s_path > s_now) & (s_path <= s_now + ahead_m)
    return torch.where(window, dx * dx + dy * dy, torch.inf).argmin(dim=1) + lo


def _project(
    paths: LoggedPaths,
    rows: torch.Tensor,
    k: torch.Tensor,
    s_now: torch.Tensor,
    ego: torch.Tensor,
    ahead_m: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The egos (N, >=2) projected onto segments k - 1 and k (each (N,)) of their path rows, the
    nearer with arc length in (s_now, s_now + ahead_m]: its arc length (N,), squared distance
    (N,; +inf: neither is in the window) and the path's heading there (N,)."""
    n_seg = paths.dx.shape[1]
    seg = torch.stack([k - 1, k], dim=1).clamp(0, n_seg - 1)  # (N, 2)
    flat = rows[:, None] * n_seg + seg
    dx, dy = paths.dx.view(-1)[flat], paths.dy.view(-1)[flat]
    at = rows[:, None] * (n_seg + 1) + seg  # the segment's start step
    rx, ry = ego[:, :1] - paths.x.view(-1)[at], ego[:, 1:2] - paths.y.view(-1)[at]
    tau = ((rx * dx + ry * dy) * paths.inv_len2.view(-1)[flat]).clamp(0.0, 1.0)
    ox, oy = rx - tau * dx, ry - tau * dy
    s_foot = paths.s_m.view(-1)[at] + tau * paths.length_m.view(-1)[flat]
    window = (s_foot > s_now) & (s_foot <= s_now + ahead_m)
    dist2, pick = torch.where(window, ox * ox + oy * oy, torch.inf).min(dim=1, keepdim=True)
    h0 = paths.heading.view(-1)[at]
    h = h0 + tau * _wrap(paths.heading.view(-1)[at + 1] - h0)
    return s_foot.gather(1, pick)[:, 0], dist2[:, 0], h.gather(1, pick)[:, 0]


@dataclass(frozen=True)
class AgentStep:
    """What :meth:`ReactiveAgents.step` wrote into its scene at step ``t``."""

    t: int
    reactive: torch.Tensor
    """(B, A) bool: the agents whose pose is not the log's (elsewhere the values are the log's)."""
    xy: torch.Tensor
    """(B, A, 2) centres."""
    heading: torch.Tensor
    """(B, A) headings."""
    vel: torch.Tensor
    """(B, A, 2) velocities."""


def own_agents(scene: Scene) -> Scene:
    """``scene`` with its own copies of the agent pose tensors (the rest shared)."""
    return dataclasses.replace(
        scene,
        agent_xy=scene.agent_xy.clone(),
        agent_heading=scene.agent_heading.clone(),
        agent_vel=scene.agent_vel.clone(),
    )


class ReactiveAgents:
    """The reactive agents of one scene (module docstring): ``scene`` is a copy of the logged
    scene whose agent poses at each step :meth:`step` overwrites; ``reset`` restores the log."""

    def __init__(self, log: Scene, params: ReactiveParams | None = None) -> None:
        self.log = log
        self.params = params or ReactiveParams()
        self.paths = LoggedPaths.build(log)
        self.s_log_m = self.paths.s_m.view(log.agent_valid.shape)  # (B, A, K)
        self.speed_log_mps = log.agent_vel.norm(dim=-1)  # (B, A, K)
        self.scene = own_agents(log)
        self._written = False
        self.horizon_steps = max(1, round(self.params.horizon_s / log.dt_s))
        self._reach_m = (
            self.params.lookahead_m
            + self.params.margin_m
            + 0.5 * log.ego_size.norm(dim=-1)[:, None]
            + 0.5 * log.agent_size.norm(dim=-1)
        )  # (B, A): farther than this (centre to centre) the ego is on no path ahead
        self._behind_m = 0.5 * (log.agent_size[..., 0] + log.ego_size.norm(dim=-1)[:, None])
        self.restart(0)

    def reset(self) -> Scene:
        """Every agent back on its log at step 0; returns the (fresh) scene copy."""
        if self._written:
            self.scene, self._written = own_agents(self.log), False
        self.restart(0)
        return self.scene

    def restart(self, t: int) -> None:
        """Every agent non-reactive, on its log at step t (the scene is left as it is)."""
        self.s_m = self.s_log_m[:, :, t].clone()
        self.speed_mps = self.speed_log_mps[:, :, t].clone()
        self.reactive = torch.zeros_like(self.s_m, dtype=torch.bool)

    def step(self, t: int, ego: torch.Tensor) -> AgentStep:
        """Move every agent from step t to t + 1 against ego states (B, 4) at step t and write
        step t + 1 of :attr:`scene`."""
        gap_m, lead_mps, trigger = self._ego_ahead(t, ego)
        self.reactive = self.reactive | trigger
        s_idm, v_idm = self._idm_step(t, gap_m, lead_mps)
        s_log, v_log = self.s_log_m[:, :, t + 1], self.speed_log_mps[:, :, t + 1]
        capped = s_idm > s_log
        v_idm = torch.where(capped, torch.minimum(v_idm, v_log), v_idm)
        self.s_m = torch.where(self.reactive, torch.minimum(s_idm, s_log), s_log)
        self.speed_mps = torch.where(self.reactive, v_idm, v_log)
        return self.write(t + 1)

    def _ego_ahead(
        self, t: int, ego: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, A) gap_m (+inf: no ego in the corridor), lead_speed_mps and the trigger at step t
        (only non-reactive agents trigger)."""
        rows, gap, lead = ego_on_paths(
            self.paths, self.s_m, self._near(t, ego), ego, self.log.ego_size,
            self.log.agent_size, self.params,
        )  # fmt: skip
        shape = self.s_m.shape
        gap_m = self.s_m.new_full((shape.numel(),), torch.inf).index_put((rows,), gap)
        lead_mps = self.s_m.new_zeros(shape.numel()).index_put((rows,), lead)
        check = (torch.isfinite(gap) & ~self.reactive.view(-1)[rows]).nonzero()[:, 0]
        rows, gap, lead = rows[check], gap[check], lead[check]
        j = torch.arange(1, self.horizon_steps + 1, device=ego.device)
        future = (t + j).clamp(max=self.paths.s_m.shape[1] - 1)
        s_path = self.paths.s_m.index_select(0, rows)  # (N', K)
        advance = s_path[:, future] - s_path[:, t : t + 1]  # (N', H): the log's travel
        ahead = gap[:, None] + lead[:, None] * (j * self.log.dt_s) - advance
        hit = ahead.amin(-1) < self.params.trigger_gap_m
        trigger = self.reactive.new_zeros(shape.numel()).index_put((rows,), hit)
        return gap_m.view(shape), lead_mps.view(shape), trigger.view(shape)

    def _near(self, t: int, ego: torch.Tensor) -> torch.Tensor:
        """(B, A) the valid agents the ego (B, 4) may be ahead of on their path: centres within
        the look-ahead (plus both half diagonals and the margin) and the ego centre not behind
        the agent's rear (along its heading at t, less the ego's half diagonal)."""
        dx = ego[:, None, 0] - self.scene.agent_xy[:, :, t, 0]
        dy = ego[:, None, 1] - self.scene.agent_xy[:, :, t, 1]
        h = self.scene.agent_heading[:, :, t]
        ahead = dx * h.cos() + dy * h.sin() > -self._behind_m
        return self.log.agent_valid[:, :, t] & ahead & (dx * dx + dy * dy <= self._reach_m**2)

    def _idm_step(
        self, t: int, gap_m: torch.Tensor, lead_mps: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, A) arc length and speed at t + 1 of every agent under IDM from its state at t."""
        p, dt, v = self.params, self.log.dt_s, self.speed_mps
        desired = self.speed_log_mps[:, :, t].clamp_min(p.min_desired_speed_mps)
        accel = idm_accel(v, lead_mps, gap_m.clamp_min(MIN_IDM_GAP_M), desired, p.idm)
        accel = torch.maximum(accel, -(v / dt).clamp(max=p.max_brake_mps2))
        return self.s_m + (v + 0.5 * dt * accel) * dt, (v + accel * dt).clamp_min(0.0)

    def write(self, t: int) -> AgentStep:
        """Write the agents' poses at step t into :attr:`scene` (the log's where not reactive)."""
        xy, heading = self.paths.pose_at(self.s_m)
        direction = torch.stack([heading.cos(), heading.sin()], dim=-1)
        m = self.reactive
        xy = torch.where(m[..., None], xy, self.log.agent_xy[:, :, t])
        heading = torch.where(m, heading, self.log.agent_heading[:, :, t])
        vel = torch.where(
            m[..., None], self.speed_mps[..., None] * direction, self.log.agent_vel[:, :, t]
        )
        self.scene.agent_xy[:, :, t] = xy
        self.scene.agent_heading[:, :, t] = heading
        self.scene.agent_vel[:, :, t] = vel
        self._written = True
        return AgentStep(t, m, xy, heading, vel)

    def state_dict(self) -> dict[str, Any]:
        """The agents' state (arc length, speed, reactive flag, each (B, A))."""
        return {"s_m": self.s_m.clone(), "speed_mps": self.speed_mps.clone(),
                "reactive": self.reactive.clone()}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any], t: int) -> AgentStep:
        """Restore :meth:`state_dict` taken at step t and write step t (earlier steps of the
        scene stay the log's: nothing reads them)."""
        dev = self.s_m.device
        self.s_m = state["s_m"].to(dev)
        self.speed_mps = state["speed_mps"].to(dev)
        self.reactive = state["reactive"].to(dev)
        return self.write(t)
