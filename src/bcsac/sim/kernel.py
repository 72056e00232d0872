"""The simulator's per-step fast path: the metrics of :func:`bcsac.sim.metrics.step_metrics`, in
closed form on per-scene packed tensors.

:func:`step_metrics` is the readable reference; this module computes the same numbers with far
fewer, purely elementwise tensor ops, because at B = 256 a step is dominated by per-op overhead
and by the slow paths of small-last-axis reductions, ``stack`` and ``where`` in CPU torch. So:

- everything is structure-of-arrays (separate x and y tensors), packed step-major once per scene;
- a cheap lower bound (centre distance minus both half diagonals) for every agent picks the pairs
  nearer than ``exact_within_m``; only those are compared exactly, in closed form: in the ego's
  frame an agent's corners span ``u +- (|l cos| + |w sin|)`` along x (and likewise along y), which
  gives the four separating-axis depths directly, and the nearest corner of either box to the
  other box (as a rectangle) gives the exact distance of disjoint boxes; the agent centre's
  (u, v) there also gives the rear sector (``u < -|v|``) of ``rear_collision``;
- the road edges near the ego come from the grid cell of the ego's centre (the cell lists every
  edge within ``edge_margin_m``, far more than the ego's half diagonal).

``tests/sim/test_kernel.py`` checks it against the reference on random and synthetic scenes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from bcsac.sim.config import SimConfig
from bcsac.sim.geometry import OVERLAP_TOL_M, TIE_TOL_M
from bcsac.sim.metrics import OFFROAD_TOL_M, StepMetrics
from bcsac.sim.scene import Scene

FAR_M = 1e6
"""Where padding lives: a missing edge sits this far away, a missing agent this much farther."""


def _split(xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return xy[..., 0].contiguous(), xy[..., 1].contiguous()


@dataclass(frozen=True)
class Agents:
    """Other agents, step-major: (K, B, A) poses and a distance penalty (0 valid, FAR_M not)."""

    x: torch.Tensor
    y: torch.Tensor
    cos: torch.Tensor
    sin: torch.Tensor
    penalty: torch.Tensor
    half_l: torch.Tensor
    """(B, A)"""
    half_w: torch.Tensor
    """(B, A)"""
    half_diag: torch.Tensor
    """(B, A)"""

    @classmethod
    def build(cls, scene: Scene) -> Agents:
        x, y = _split(scene.agent_xy.permute(2, 0, 1, 3))
        heading = scene.agent_heading.permute(2, 0, 1)
        penalty = (~scene.agent_valid.permute(2, 0, 1)).to(x.dtype) * FAR_M
        return cls(
            x,
            y,
            heading.cos().contiguous(),
            heading.sin().contiguous(),
            penalty.contiguous(),
            0.5 * scene.agent_size[..., 0],
            0.5 * scene.agent_size[..., 1],
            0.5 * scene.agent_size.norm(dim=-1),
        )

    def write(self, t: int, mask: torch.Tensor, xy: torch.Tensor, heading: torch.Tensor) -> None:
        """Overwrite the poses at step t where ``mask`` (B, A) holds with centres (B, A, 2) and
        headings (B, A) (the reactive agents of :mod:`bcsac.sim.reactive`); in place."""
        for packed, value in (
            (self.x, xy[..., 0]),
            (self.y, xy[..., 1]),
            (self.cos, heading.cos()),
            (self.sin, heading.sin()),
        ):
            packed[t] = torch.where(mask, value, packed[t])


@dataclass(frozen=True)
class Edges:
    """Road-edge segments flattened over the batch (one far dummy per segment for padding), and
    each grid cell's candidates as flat indices into them."""

    ax: torch.Tensor
    ay: torch.Tensor
    dx: torch.Tensor
    dy: torch.Tensor
    inv_len2: torch.Tensor
    inv_len: torch.Tensor
    cells: torch.Tensor
    """(B * C, M) int64 flat edge index."""
    origin_x: torch.Tensor
    origin_y: torch.Tensor
    cell_m: float
    shape: tuple[int, int]

    @classmethod
    def build(cls, scene: Scene) -> Edges:
        n_b, n_e = scene.edge_valid.shape
        pad = scene.edge_a.new_full((n_b, 1, 2), FAR_M)
        a = torch.cat([scene.edge_a, pad], 1)
        d = torch.cat([scene.edge_b - scene.edge_a, torch.ones_like(pad)], 1)
        a = torch.where(torch.cat([scene.edge_valid, pad[..., 0] > 0], 1)[..., None], a, FAR_M)
        len2 = (d * d).sum(-1).clamp_min(torch.finfo(d.dtype).tiny)
        base = torch.arange(n_b, device=a.device)[:, None, None] * (n_e + 1)
        cells = torch.where(scene.edge_cells >= 0, scene.edge_cells, n_e) + base
        ax, ay = _split(a.reshape(-1, 2))
        dx, dy = _split(d.reshape(-1, 2))
        return cls(
            ax,
            ay,
            dx,
            dy,
            (1.0 / len2).reshape(-1),
            len2.rsqrt().reshape(-1),
            cells.reshape(-1, cells.shape[-1]),
            scene.grid_origin[:, 0].contiguous(),
            scene.grid_origin[:, 1].contiguous(),
            scene.grid_cell_m,
            scene.grid_shape,
        )

    def near(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """(B,) ego centre -> (B, M) flat indices of the edges listed for its grid cell."""
        nx, ny = self.shape
        i = ((x - self.origin_x) / self.cell_m).floor().clamp(0, nx - 1).long()
        j = ((y - self.origin_y) / self.cell_m).floor().clamp(0, ny - 1).long()
        row = torch.arange(x.shape[0], device=x.device) * (nx * ny) + i * ny + j
        return self.cells.index_select(0, row)


@dataclass(frozen=True)
class StepKernel:
    """Everything :meth:`metrics` needs, packed once per scene."""

    agents: Agents
    edges: Edges
    half_l: torch.Tensor
    """(B,) ego half length."""
    half_w: torch.Tensor
    """(B,) ego half width."""
    half_diag: torch.Tensor
    """(B,) ego half diagonal."""

    @classmethod
    def build(cls, scene: Scene) -> StepKernel:
        return cls(
            Agents.build(scene),
            Edges.build(scene),
            0.5 * scene.ego_size[:, 0].contiguous(),
            0.5 * scene.ego_size[:, 1].contiguous(),
            0.5 * scene.ego_size.norm(dim=-1),
        )

    def metrics(self, t: int, pose: torch.Tensor, cfg: SimConfig) -> StepMetrics:
        """Metrics of ego poses (B, >=3: x, y, heading) at step t, as ``step_metrics`` gives
        them, except that ``min_distance_m`` is exact only below ``cfg.exact_within_m`` (beyond
        it, a lower bound)."""
        x, y, h = pose[:, 0], pose[:, 1], pose[:, 2]
        cos_h, sin_h = h.cos(), h.sin()
        near_miss_m = cfg.near_miss_m
        collision, rear, distance = self._agents(t, x, y, cos_h, sin_h, cfg.exact_within_m)
        edge = self._edge_distance(x, y, cos_h, sin_h)
        return StepMetrics(
            collision=collision,
            min_distance_m=distance,
            near_miss=distance < near_miss_m,
            offroad=edge > OFFROAD_TOL_M,
            edge_distance_m=edge,
            rear_collision=rear,
        )

    def _agents(
        self,
        t: int,
        x: torch.Tensor,
        y: torch.Tensor,
        cos_h: torch.Tensor,
        sin_h: torch.Tensor,
        exact_within_m: float,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B,) collision, rear collision (every overlapping agent's centre in the ego's rear
        sector) and ego-to-nearest-box distance at step t: exact where the cheap lower bound
        (centre distance minus both half diagonals) is below ``exact_within_m``, that bound
        elsewhere, inf without agents. Only the near pairs get the exact box test."""
        ag = self.agents
        dx, dy = ag.x[t] - x[:, None], ag.y[t] - y[:, None]
        bound = (
            (dx * dx + dy * dy).sqrt() - (self.half_diag[:, None] + ag.half_diag) + ag.penalty[t]
        )
        b, a = (bound < exact_within_m).nonzero(as_tuple=True)
        overlap, gap, rear = _box_pairs(
            dx[b, a],
            dy[b, a],
            cos_h[b],
            sin_h[b],
            self.half_l[b],
            self.half_w[b],
            ag.cos[t][b, a],
            ag.sin[t][b, a],
            ag.half_l[b, a],
            ag.half_w[b, a],
        )
        distance = bound.index_put((b, a), gap * ~overlap)
        distance = distance.amin(-1) if distance.shape[-1] else x.new_full(x.shape, FAR_M)
        collision = torch.zeros_like(x).index_add_(0, b, overlap.to(x.dtype)) > 0
        not_rear = torch.zeros_like(x).index_add_(0, b, (overlap & ~rear).to(x.dtype)) > 0
        distance = torch.where(distance >= 0.5 * FAR_M, torch.inf, distance)
        return collision, collision & ~not_rear, distance

    def _edge_distance(
        self, x: torch.Tensor, y: torch.Tensor, cos_h: torch.Tensor, sin_h: torch.Tensor
    ) -> torch.Tensor:
        """(B,) largest signed road-edge distance over the ego's 4 corners (inf: no edge near)."""
        e = self.edges
        idx = e.near(x, y)[:, None, :]  # (B, 1, M): the same candidates for all 4 corners
        signs_l = x.new_tensor([1.0, 1.0, -1.0, -1.0])
        signs_w = x.new_tensor([1.0, -1.0, -1.0, 1.0])
        lx, ly = self.half_l * cos_h, self.half_l * sin_h
        wx, wy = -self.half_w * sin_h, self.half_w * cos_h
        cx = (x[:, None] + signs_l * lx[:, None] + signs_w * wx[:, None])[..., None]  # (B, 4, 1)
        cy = (y[:, None] + signs_l * ly[:, None] + signs_w * wy[:, None])[..., None]
        signed = _signed_to_segments(
            cx - e.ax[idx], cy - e.ay[idx], e.dx[idx], e.dy[idx], e.inv_len2[idx], e.inv_len[idx]
        )  # (B, 4)
        out = signed.amax(-1)
        return torch.where(out.abs() >= 0.5 * FAR_M, torch.inf, out)


def _box_pairs(
    dx: torch.Tensor,
    dy: torch.Tensor,
    cos_h: torch.Tensor,
    sin_h: torch.Tensor,
    el: torch.Tensor,
    ew: torch.Tensor,
    agent_cos: torch.Tensor,
    agent_sin: torch.Tensor,
    al: torch.Tensor,
    aw: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Overlap, exact distance and rear sector of N box pairs (all (N,)): the agent centre offset
    (dx, dy) from the ego, ego heading (cos, sin) and half sizes (el, ew), agent heading and half
    sizes. The rear sector is :func:`bcsac.sim.metrics.in_rear_sector`: the agent centre at
    ``u < -|v|`` in the ego frame.

    In the ego frame the agent's corners span u +- (al |cos r| + aw |sin r|) along x (r = the
    relative heading), so the separating-axis depths are closed-form; for disjoint boxes the
    distance is the nearest corner of either box to the other box, as a rectangle."""
    rel_c = agent_cos * cos_h + agent_sin * sin_h  # cos, sin of agent heading - ego heading
    rel_s = agent_sin * cos_h - agent_cos * sin_h
    u, v = cos_h * dx + sin_h * dy, cos_h * dy - sin_h * dx  # agent centre, ego frame
    u2, v2 = -(rel_c * u + rel_s * v), rel_s * u - rel_c * v  # ego centre, agent frame
    arc, ars = rel_c.abs(), rel_s.abs()
    depth = torch.minimum(
        torch.minimum(el + al * arc + aw * ars - u.abs(), ew + al * ars + aw * arc - v.abs()),
        torch.minimum(al + el * arc + ew * ars - u2.abs(), aw + el * ars + ew * arc - v2.abs()),
    )
    scale = u.abs() + v.abs() + el + al
    overlap = depth > (8.0 * torch.finfo(dx.dtype).eps * scale).clamp_min(OVERLAP_TOL_M)
    gap = torch.minimum(
        _corners_to_rect(u, v, al * rel_c, aw * rel_s, al * rel_s, aw * rel_c, el, ew),
        _corners_to_rect(u2, v2, el * rel_c, -ew * rel_s, -el * rel_s, ew * rel_c, al, aw),
    )
    return overlap, gap, u < -v.abs()


def _corners_to_rect(
    u: torch.Tensor,
    v: torch.Tensor,
    p: torch.Tensor,
    q: torch.Tensor,
    r: torch.Tensor,
    w: torch.Tensor,
    half_l: torch.Tensor,
    half_w: torch.Tensor,
) -> torch.Tensor:
    """Distance from the 4 corners (u + (+-p -+ q), v + (+-r +- w)) of a box to the rectangle
    |x| <= half_l, |y| <= half_w (0 for a corner inside): the corners are the four sign pairs
    (p - q, r + w), (p + q, r - w), (-p + q, -r - w), (-p - q, -r + w)."""
    best = None
    for cx, cy in ((p - q, r + w), (p + q, r - w), (q - p, -r - w), (-p - q, w - r)):
        ox = ((u + cx).abs() - half_l).clamp_min(0.0)
        oy = ((v + cy).abs() - half_w).clamp_min(0.0)
        d2 = ox * ox + oy * oy
        best = d2 if best is None else torch.minimum(best, d2)
    assert best is not None
    return best.sqrt()


def _signed_to_segments(
    px: torch.Tensor,
    py: torch.Tensor,
    dx: torch.Tensor,
    dy: torch.Tensor,
    inv_len2: torch.Tensor,
    inv_len: torch.Tensor,
) -> torch.Tensor:
    """Signed distance of points (B, 1) (given relative to each segment start) to segments (B, M),
    by the tie rule of :func:`bcsac.sim.geometry.signed_distance_to_edges` -> (B,)."""
    t = ((px * dx + py * dy) * inv_len2).clamp(0.0, 1.0)
    ox, oy = px - t * dx, py - t * dy
    dist = (ox * ox + oy * oy).sqrt()
    side = (dx * py - dy * px) * inv_len
    nearest = dist.amin(-1, keepdim=True)
    perpendicular = side.abs() / dist.clamp_min(1e-30)
    tied = (dist <= nearest + TIE_TOL_M).to(dist.dtype)
    pick = (tied * (1.0 + perpendicular)).argmax(-1, keepdim=True)
    left = side.gather(-1, pick) > 0.0
    nearest = nearest.squeeze(-1)
    return nearest - 2.0 * nearest * left.squeeze(-1)
