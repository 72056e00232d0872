"""Ego-centric observations of a :class:`~bcsac.sim.scene.Scene` at one step (torch, batched).

Everything is expressed in the ego frame (centred on the ego box, x forward along its heading,
y to its left) and divided by the scales of :class:`~bcsac.sim.config.ObservationConfig`.
Shapes: ``B`` scenes; ``K``, ``P``, ``L``, ``R`` the configured numbers of agents, road points,
lights and route points. Padded rows are zero and False in their mask. The features of each
group are listed in ``docs/simulator.md`` (## Observations) and in the constants below.

An :class:`Observer` packs a scene once (step-major agent and light tables, one road table) so
that a step is about 90 small tensor ops: index_select rows, rotate by one bmm, concatenate.
:func:`observe` keeps one Observer per live scene and configuration.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F  # noqa: N812

from bcsac.schema import AgentType, LightState, MapFeatureType
from bcsac.sim.config import ObservationConfig
from bcsac.sim.scene import Scene

__all__ = [
    "EGO_FEATURES",
    "AGENT_FEATURES",
    "ROAD_FEATURES",
    "LIGHT_FEATURES",
    "ROUTE_FEATURES",
    "Observation",
    "Observer",
    "observe",
    "observer_for",
    "ego_cell",
    "observation_shapes",
]

NUM_AGENT_TYPES = len(AgentType)
NUM_MAP_TYPES = len(MapFeatureType)
NUM_LIGHT_STATES = len(LightState)
EGO_FEATURES = 3
"""speed / speed_scale, length / size_scale, width / size_scale."""
AGENT_FEATURES = 8 + NUM_AGENT_TYPES
"""x, y (/ position_scale), cos, sin of the relative heading, relative vx, vy (/ speed_scale),
length, width (/ size_scale), one-hot AgentType (4): 12."""
ROAD_FEATURES = 4 + NUM_MAP_TYPES
"""x, y (/ position_scale), direction cos, sin in the ego frame, one-hot MapFeatureType (5): 9."""
LIGHT_FEATURES = 2 + NUM_LIGHT_STATES
"""x, y (/ position_scale), one-hot LightState at the step (4): 6."""
ROUTE_FEATURES = 2
"""x, y (/ position_scale)."""


@dataclass(frozen=True)
class Observation:
    """What the policy sees at one step, for B scenes."""

    ego: torch.Tensor
    """(B, EGO_FEATURES) float."""
    agents: torch.Tensor
    """(B, K, AGENT_FEATURES) float: the K nearest valid agents, nearest first."""
    agents_mask: torch.Tensor
    """(B, K) bool."""
    road: torch.Tensor
    """(B, P, ROAD_FEATURES) float: the road points of the ego's index cell, nearest first."""
    road_mask: torch.Tensor
    """(B, P) bool."""
    lights: torch.Tensor
    """(B, L, LIGHT_FEATURES) float: the L nearest traffic lights, nearest first."""
    lights_mask: torch.Tensor
    """(B, L) bool."""
    route: torch.Tensor
    """(B, R, ROUTE_FEATURES) float: the next R route points from the ego's projection on."""
    route_mask: torch.Tensor
    """(B, R) bool."""

    def to(self, device: torch.device | str) -> Observation:
        """The same observation on ``device``."""
        return Observation(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})


def observation_shapes(cfg: ObservationConfig) -> dict[str, tuple[int, ...]]:
    """Per-scene shape of each :class:`Observation` field (without the batch axis)."""
    return {
        "ego": (EGO_FEATURES,),
        "agents": (cfg.num_agents, AGENT_FEATURES),
        "agents_mask": (cfg.num_agents,),
        "road": (cfg.num_road_points, ROAD_FEATURES),
        "road_mask": (cfg.num_road_points,),
        "lights": (cfg.num_lights, LIGHT_FEATURES),
        "lights_mask": (cfg.num_lights,),
        "route": (cfg.num_route_points, ROUTE_FEATURES),
        "route_mask": (cfg.num_route_points,),
    }


_FAR2 = 1e30
"""Squared distance added to invalid entries before a nearest search."""


def _one_hot(code: torch.Tensor, n: int, dtype: torch.dtype) -> torch.Tensor:
    """(...) int codes -> (..., n) one-hot (codes outside 0..n-1 give all zeros)."""
    return (code[..., None] == torch.arange(n, device=code.device)).to(dtype)


def _pad(x: torch.Tensor, n: int) -> torch.Tensor:
    """Zero-pad (or cut) axis 1 of ``x`` to ``n``."""
    if x.shape[1] >= n:
        return x[:, :n]
    return F.pad(x, [0, 0] * (x.dim() - 2) + [0, n - x.shape[1]])


def _rows(table: torch.Tensor) -> torch.Tensor:
    """(B, N, F) -> (B * N, F) contiguous, with one zero row when empty (so 0 can be indexed)."""
    flat = table.reshape(-1, table.shape[-1]).contiguous()
    return flat if flat.shape[0] else flat.new_zeros(1, flat.shape[-1])


def _rotate(pairs: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
    """(B, N, 2m) rows of m vectors, (B, 2, 2) rotations -> the vectors times ``rot``."""
    n_b, n, width = pairs.shape
    return torch.bmm(pairs.reshape(n_b, n * width // 2, 2), rot).reshape(n_b, n, width)


def _nearest(
    dx: torch.Tensor, dy: torch.Tensor, valid: torch.Tensor, n: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N) offsets from the ego and mask -> indices (B, min(n, N)) of the nearest valid ones,
    nearest first, and their mask (False where fewer are valid)."""
    dist = dx * dx + dy * dy + (~valid) * _FAR2  # additive: torch.where is slow on CPU here
    d, idx = torch.topk(dist, min(n, dist.shape[1]), dim=1, largest=False, sorted=True)
    return idx, d < 0.5 * _FAR2


def ego_cell(scene: Scene, xy: torch.Tensor) -> torch.Tensor:
    """(B, 2) positions, local frame -> (B,) int64 flat index of their grid cell (clamped)."""
    nx, ny = scene.grid_shape
    ij = torch.floor((xy - scene.grid_origin) / scene.grid_cell_m).long()
    return ij[:, 0].clamp(0, nx - 1) * ny + ij[:, 1].clamp(0, ny - 1)


@dataclass(frozen=True)
class _Frame:
    """The ego frame of B states."""

    xy: torch.Tensor
    """(B, 1, 2) ego position, local scene frame."""
    rot: torch.Tensor
    """(B, 2, 2): (p - xy) @ rot is p in the ego frame."""
    vel: torch.Tensor
    """(B, 1, 2) ego velocity, scene axes."""

    @staticmethod
    def of(ego_state: torch.Tensor) -> _Frame:
        cos, sin = torch.cos(ego_state[:, 2]), torch.sin(ego_state[:, 2])
        rot = torch.stack([cos, -sin, sin, cos], dim=1).view(-1, 2, 2)
        vel = ego_state[:, 3:4, None] * rot[:, None, :, 0]  # speed * (cos, sin)
        return _Frame(ego_state[:, None, :2], rot, vel)


class Observer:
    """:func:`observe` for one scene: packs its tensors once, then ``observer(t, ego_state)``.

    Holds step-major copies of the agent states (about 1.2x ``agent_xy + agent_vel``) and of the
    one-hot light states, and one (B * Pm, 9) road table; it keeps no reference to the scene.
    """

    def __init__(self, scene: Scene, cfg: ObservationConfig | None = None) -> None:
        self.cfg = cfg = cfg or ObservationConfig()
        width = scene.road_cells.shape[2]
        if width < cfg.num_road_points:
            raise ValueError(
                f"the scene's road_cells list {width} points per cell, fewer than "
                f"num_road_points={cfg.num_road_points}; build it with this ObservationConfig"
            )
        self.num_steps = scene.num_steps
        dev, dtype = scene.ego_log.device, scene.ego_log.dtype
        n_b = scene.batch_size
        self._batch = torch.arange(n_b, device=dev)[:, None]
        self._ego_size = scene.ego_size / cfg.size_scale_m
        self._pack_agents(scene, dtype)
        self._pack_road(scene, dtype)
        self._pack_lights(scene, dtype)
        self._pack_route(scene)

    def _pack_agents(self, scene: Scene, dtype: torch.dtype) -> None:
        n_b, n_a, n_k = scene.agent_valid.shape
        h = scene.agent_heading
        dyn = torch.cat([scene.agent_xy, torch.stack([h.cos(), h.sin()], -1), scene.agent_vel], -1)
        self._agent_dyn = (
            dyn.permute(2, 0, 1, 3).contiguous().view(n_k, n_b * n_a, 6)
        )  # x y cos sin vx vy
        self._agent_valid = scene.agent_valid.permute(2, 0, 1).contiguous()  # (K, B, A)
        kind = _one_hot(scene.agent_type, NUM_AGENT_TYPES, dtype)
        self._agent_static = _rows(torch.cat([scene.agent_size / self.cfg.size_scale_m, kind], -1))
        pos, vel = 1.0 / self.cfg.position_scale_m, 1.0 / self.cfg.speed_scale_mps
        self._agent_scale = torch.tensor([pos, pos, 1, 1, vel, vel], dtype=dtype, device=h.device)
        self._agent_off = self._batch * n_a

    def _pack_road(self, scene: Scene, dtype: torch.dtype) -> None:
        kind = _one_hot(scene.road_type, NUM_MAP_TYPES, dtype)
        self._road = _rows(torch.cat([scene.road_xy, scene.road_dir, kind], -1))  # x y dx dy type
        n_b, n_c, _ = scene.road_cells.shape
        self._road_cells = _rows(scene.road_cells[..., : self.cfg.num_road_points])
        self._road_off = self._batch * scene.road_xy.shape[1]
        self._cell_off = self._batch[:, 0] * n_c
        self._grid_origin, self._cell_m = scene.grid_origin, scene.grid_cell_m
        self._grid_shape = scene.grid_shape
        pos = 1.0 / self.cfg.position_scale_m
        self._road_scale = torch.tensor([pos, pos, 1, 1], dtype=dtype, device=self._road.device)

    def _pack_lights(self, scene: Scene, dtype: torch.dtype) -> None:
        n_b, n_l, n_k = scene.light_state.shape
        state = _one_hot(scene.light_state.permute(2, 0, 1), NUM_LIGHT_STATES, dtype)
        self._light_state = state.contiguous().view(n_k, n_b * n_l, NUM_LIGHT_STATES)
        if n_l == 0:
            self._light_state = torch.zeros(
                n_k, 1, NUM_LIGHT_STATES, dtype=dtype, device=state.device
            )
        self._light_xy = _rows(scene.light_xy)
        self._light_x, self._light_y = scene.light_xy[..., 0], scene.light_xy[..., 1]
        self._light_valid = scene.light_valid
        self._light_off = self._batch * n_l

    def _pack_route(self, scene: Scene) -> None:
        xy, valid = scene.route_xy, scene.route_valid
        step = torch.diff(xy, dim=1) * (valid[:, 1:] & valid[:, :-1])[..., None]
        step = F.pad(step, (0, 0, 0, 1))  # (B, R, 2): to the next valid point, 0 at the end
        self._route = _rows(torch.cat([xy, step], dim=-1))  # x y step_x step_y
        self._route_x, self._route_y = xy[..., 0], xy[..., 1]
        self._route_valid = valid
        self._route_xy = _rows(xy)
        self._route_off = self._batch * xy.shape[1]
        self._route_steps = torch.arange(self.cfg.num_route_points, device=xy.device)

    def __call__(self, t: int, ego_state: torch.Tensor) -> Observation:
        """The observation at step ``t`` (0 .. num_steps) of ego states (B, 4)."""
        if not 0 <= t <= self.num_steps:
            raise IndexError(f"step {t} is outside 0..{self.num_steps}")
        frame = _Frame.of(ego_state)
        ego = torch.cat([ego_state[:, 3:4] / self.cfg.speed_scale_mps, self._ego_size], dim=-1)
        agents, agents_mask = self._agents(t, frame)
        road, road_mask = self._road_points(frame)
        lights, lights_mask = self._lights(t, frame)
        route, route_mask = self._route_points(frame)
        return Observation(
            ego=ego,
            agents=agents,
            agents_mask=agents_mask,
            road=road,
            road_mask=road_mask,
            lights=lights,
            lights_mask=lights_mask,
            route=route,
            route_mask=route_mask,
        )

    def _agents(self, t: int, frame: _Frame) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, K, AGENT_FEATURES) features of the K nearest agents valid at step t, (B, K)."""
        n_b, n_a = self._agent_valid.shape[1:]
        dyn = self._agent_dyn[t]  # (B * A, 6)
        xy = dyn.view(n_b, n_a, 6)
        dx, dy = xy[..., 0] - frame.xy[..., 0], xy[..., 1] - frame.xy[..., 1]
        idx, mask = _nearest(dx, dy, self._agent_valid[t], self.cfg.num_agents)
        flat = (idx + self._agent_off).view(-1)
        origin = torch.cat([frame.xy, torch.zeros_like(frame.xy), frame.vel], dim=-1)
        rel = dyn.index_select(0, flat).view(n_b, -1, 6) - origin
        rel = _rotate(rel, frame.rot) * self._agent_scale
        static = self._agent_static.index_select(0, flat).view(n_b, -1, 6)
        feats = torch.cat([rel, static], dim=-1) * mask[..., None]
        return _pad(feats, self.cfg.num_agents), _pad(mask, self.cfg.num_agents)

    def _road_points(self, frame: _Frame) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, P, ROAD_FEATURES) features of the road points listed for the ego's cell, (B, P)."""
        nx, ny = self._grid_shape
        ij = torch.floor((frame.xy[:, 0] - self._grid_origin) / self._cell_m).long()
        cell = ij[:, 0].clamp(0, nx - 1) * ny + ij[:, 1].clamp(0, ny - 1)
        idx = self._road_cells.index_select(0, cell + self._cell_off)  # (B, P)
        mask = idx >= 0  # road_cells lists valid road points only
        flat = (idx.clamp(min=0) + self._road_off).view(-1)
        rows = self._road.index_select(0, flat).view(idx.shape[0], -1, ROAD_FEATURES)
        geo = rows[..., :4] - F.pad(frame.xy, (0, 2))
        geo = _rotate(geo, frame.rot) * self._road_scale
        return torch.cat([geo, rows[..., 4:]], dim=-1) * mask[..., None], mask

    def _lights(self, t: int, frame: _Frame) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, L, LIGHT_FEATURES) features of the L nearest lights, (B, L) mask."""
        dx, dy = self._light_x - frame.xy[..., 0], self._light_y - frame.xy[..., 1]
        idx, mask = _nearest(dx, dy, self._light_valid, self.cfg.num_lights)
        flat = (idx + self._light_off).view(-1)
        xy = self._light_xy.index_select(0, flat).view(idx.shape[0], -1, 2) - frame.xy
        xy = _rotate(xy, frame.rot) / self.cfg.position_scale_m
        state = self._light_state[t].index_select(0, flat).view(idx.shape[0], -1, NUM_LIGHT_STATES)
        feats = torch.cat([xy, state], dim=-1) * mask[..., None]
        return _pad(feats, self.cfg.num_lights), _pad(mask, self.cfg.num_lights)

    def route_start(self, xy: torch.Tensor) -> torch.Tensor:
        """(B, 1, 2) positions -> (B, 1) index of the first route point at or past their
        projection: the nearest valid point, or the next one when the position is beyond it."""
        dx, dy = self._route_x - xy[..., 0], self._route_y - xy[..., 1]
        near = (dx * dx + dy * dy + (~self._route_valid) * _FAR2).argmin(1, True)
        row = self._route.index_select(0, (near + self._route_off).view(-1))  # (B, 4)
        along = ((xy[:, 0] - row[:, :2]) * row[:, 2:]).sum(-1, keepdim=True)
        return near + (along > 0).long()  # step is 0 at the end: never past the last point

    def _route_points(self, frame: _Frame) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, R, 2) the next R route points in the ego frame, (B, R) mask (False past the end)."""
        n_route = self._route_valid.shape[1]
        idx = self.route_start(frame.xy) + self._route_steps  # (B, R)
        mask = idx < n_route
        idx = idx.clamp(max=n_route - 1)
        mask &= self._route_valid.gather(1, idx)
        rows = self._route_xy.index_select(0, (idx + self._route_off).view(-1))
        xy = _rotate(rows.view(idx.shape[0], -1, 2) - frame.xy, frame.rot)
        return xy * (mask[..., None] / self.cfg.position_scale_m), mask


_OBSERVERS: dict[tuple[int, ObservationConfig], Observer] = {}


def observer_for(scene: Scene, cfg: ObservationConfig | None = None) -> Observer:
    """The :class:`Observer` of ``scene`` and ``cfg``, made on first use and dropped with the
    scene (the scene's tensors are taken as unchanging)."""
    cfg = cfg or ObservationConfig()
    key = (id(scene), cfg)
    observer = _OBSERVERS.get(key)
    if observer is None:
        observer = _OBSERVERS[key] = Observer(scene, cfg)
        weakref.finalize(scene, _OBSERVERS.pop, key, None)
    return observer


def observe(
    scene: Scene, t: int, ego_state: torch.Tensor, cfg: ObservationConfig | None = None
) -> Observation:
    """The observation of every scene at step ``t`` (0 .. num_steps) for ego states (B, 4)
    [x_m, y_m, heading_rad, speed_mps] in the scene's local frame.

    The first call for a scene packs it (:class:`Observer`, kept while the scene lives).
    """
    return observer_for(scene, cfg)(t, ego_state)
