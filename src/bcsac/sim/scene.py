"""What the simulator runs on: B segments as torch tensors on one device (the contract between the
scene builder, the metrics, the observations, the policies and the environment).

K = T + 1 states per segment (151), A other-agent slots, E road-edge segments, Pm road points,
L traffic lights, R route points, C = nx * ny cells of the per-segment spatial index. Padded
entries are False in their valid mask (and index -1 in the cell lists).

Positions are float32 in a local frame per segment: world coordinates minus ``origin_xy`` (the
logged ego position at t = 0), so float32 keeps millimetres even in city-scale map frames.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import torch


@dataclass(frozen=True)
class Scene:
    """B segments ready to simulate."""

    segment_id: tuple[str, ...]
    """(B,) dataset segment ids."""
    dt_s: float
    """Step length, s."""
    origin_xy: torch.Tensor
    """(B, 2) float64: world position of each segment's local frame origin, m."""
    ego_log: torch.Tensor
    """(B, K, 4) float: logged ego x_m, y_m, heading_rad (unwrapped), signed speed_mps."""
    ego_size: torch.Tensor
    """(B, 2) float: ego box length_m, width_m."""
    ego_start: torch.Tensor
    """(B, 4) float: the simulation's start state (the fitted s0 where actions exist, else the
    logged state at t = 0)."""
    expert_actions: torch.Tensor
    """(B, T, 2) float: inferred (steer_rad, accel_mps2); zeros where ``has_actions`` is False."""
    has_actions: torch.Tensor
    """(B,) bool: the dataset had inferred actions for this segment's ego."""
    agent_xy: torch.Tensor
    """(B, A, K, 2) float: other agents' logged box centres."""
    agent_heading: torch.Tensor
    """(B, A, K) float, rad."""
    agent_vel: torch.Tensor
    """(B, A, K, 2) float, m/s."""
    agent_size: torch.Tensor
    """(B, A, 2) float: length_m, width_m."""
    agent_type: torch.Tensor
    """(B, A) int64 :class:`bcsac.schema.AgentType`."""
    agent_valid: torch.Tensor
    """(B, A, K) bool: the agent exists at that step (it appears and disappears by this mask)."""
    edge_a: torch.Tensor
    """(B, E, 2) float: start of each road-edge segment (drivable surface on its left)."""
    edge_b: torch.Tensor
    """(B, E, 2) float: end of each road-edge segment."""
    edge_valid: torch.Tensor
    """(B, E) bool."""
    grid_origin: torch.Tensor
    """(B, 2) float: lower-left corner of each segment's index grid, m."""
    grid_cell_m: float
    """Cell size of the index grid, m."""
    grid_shape: tuple[int, int]
    """(nx, ny) cells; cell (i, j) has flat index i * ny + j. Points outside clamp to the border."""
    edge_cells: torch.Tensor
    """(B, C, M) int64: the (up to M) road-edge segments within ``edge_margin_m`` of each cell,
    nearest first, -1 padded."""
    road_xy: torch.Tensor
    """(B, Pm, 2) float: road-graph points (polyline vertices of every map feature)."""
    road_dir: torch.Tensor
    """(B, Pm, 2) float: unit direction of the polyline at each point."""
    road_type: torch.Tensor
    """(B, Pm) int64 :class:`bcsac.schema.MapFeatureType`."""
    road_valid: torch.Tensor
    """(B, Pm) bool."""
    road_cells: torch.Tensor
    """(B, C, P) int64: the P road points nearest each cell's centre, nearest first, -1 padded."""
    light_xy: torch.Tensor
    """(B, L, 2) float."""
    light_state: torch.Tensor
    """(B, L, K) int64 :class:`bcsac.schema.LightState` per step."""
    light_valid: torch.Tensor
    """(B, L) bool."""
    route_xy: torch.Tensor
    """(B, R, 2) float: the route (expert path extended along lanes), resampled every
    ``route_spacing_m``."""
    route_s: torch.Tensor
    """(B, R) float: arc length of each route point from the route start, m."""
    route_valid: torch.Tensor
    """(B, R) bool."""

    @property
    def batch_size(self) -> int:
        return int(self.ego_log.shape[0])

    @property
    def num_steps(self) -> int:
        """T, actions per episode."""
        return int(self.ego_log.shape[1]) - 1

    @property
    def device(self) -> torch.device:
        return self.ego_log.device

    def take(self, index: torch.Tensor) -> Scene:
        """The scenes ``index`` (M,) of this batch (int64 tensor)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, torch.Tensor):
                out[f.name] = value[index.to(value.device)]
            elif f.name == "segment_id":
                out[f.name] = tuple(value[i] for i in index.tolist())
            else:
                out[f.name] = value
        return Scene(**out)
