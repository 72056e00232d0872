"""Simulator fixtures: the train scenes of the shared synthetic dataset (``sim_ds``, in
tests/conftest.py, built once per session) and a tiny hand-made :class:`SegmentArrays` with known
geometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bcsac.datasets.api import SegmentArrays
from bcsac.schema import LightState, MapFeatureType
from bcsac.sim.load import load_scenes
from bcsac.sim.scene import Scene
from tests.conftest import SIM_INGEST, SIM_SYNTH

__all__ = ["SIM_INGEST", "SIM_SYNTH", "tiny_arrays"]


@pytest.fixture(scope="session")
def train_scene(sim_ds: Path) -> Scene:
    """Every train segment of :func:`sim_ds` as one CPU Scene (default configs)."""
    return load_scenes(sim_ds, "train")


# ----------------------------------------------------------------------------- hand-made arrays

TINY_STEPS = 11
TINY_ORIGIN = np.array([[1000.0, 2000.0], [-500.0, 300.0]])
"""World position of each tiny segment's ego at t = 0."""


def _square(lo: float, hi: float, ylo: float, yhi: float, step: float) -> np.ndarray:
    """Closed counter-clockwise rectangle, vertices every ``step`` m."""
    corners = np.array([[lo, ylo], [hi, ylo], [hi, yhi], [lo, yhi], [lo, ylo]])
    parts = []
    for a, b in zip(corners[:-1], corners[1:], strict=True):
        n = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
        parts.append(a + (b - a) * np.linspace(0.0, 1.0, n + 1)[:-1, None])
    return np.concatenate(parts + [corners[-1:]])


def _maps() -> list[list[tuple[int, np.ndarray]]]:
    """Per tiny segment, its polylines (type, (n, 2) local vertices)."""
    lane = np.stack([np.linspace(-15.0, 55.0, 8), np.zeros(8)], axis=1)
    cross = np.array([[30.0, -8.0], [30.0, 8.0]])
    seg0 = [
        (MapFeatureType.ROAD_EDGE, _square(-20.0, 60.0, -10.0, 10.0, 7.0)),
        (MapFeatureType.LANE_CENTERLINE, lane),
        (MapFeatureType.CROSSWALK, cross),
    ]
    seg1 = [
        (MapFeatureType.ROAD_EDGE, np.array([[6.0, -5.0], [6.0, 25.0]])),  # drivable at x < 6
        (MapFeatureType.ROAD_EDGE, np.array([[-6.0, 25.0], [-6.0, -5.0]])),
        (MapFeatureType.STOP_LINE, np.array([[-4.0, 12.0], [4.0, 12.0]])),
    ]
    return [seg0, seg1]


def tiny_arrays() -> SegmentArrays:
    """Two segments of 11 steps (dt 0.1 s) in city-scale world coordinates.

    Segment 0: ego at (1000, 2000) driving +x at 5 m/s inside an 80 x 20 m counter-clockwise
    ROAD_EDGE rectangle; agent 1 ahead (invalid at steps 3-5), agent 2 a pedestrian, agent 3
    never valid; two lights; a route along x with uneven vertex spacing and a repeated vertex.
    Segment 1: ego at (-500, 300) reversing (velocity against the heading) with its heading
    crossing +-pi, between two straight road edges; one agent; no lights; a short route.
    """
    s, a1, k = 2, 4, TINY_STEPS
    t = np.arange(k) * 0.1
    x, y = np.zeros((s, a1, k)), np.zeros((s, a1, k))
    heading = np.zeros((s, a1, k), np.float32)
    vx, vy = np.zeros((s, a1, k), np.float32), np.zeros((s, a1, k), np.float32)
    valid = np.zeros((s, a1, k), bool)
    x[0, 0], y[0, 0], vx[0, 0], valid[0, 0] = 5.0 * t, 0.0, 5.0, True
    x[0, 1], y[0, 1], vx[0, 1], valid[0, 1] = 12.0 + 3.0 * t, 1.0, 3.0, True
    valid[0, 1, 3:6] = False
    x[0, 2], y[0, 2], vy[0, 2], heading[0, 2], valid[0, 2] = 8.0, -6.0 + t, 1.0, np.pi / 2, True
    h1 = np.pi - 0.2 + 0.04 * np.arange(k)  # crosses pi: stored wrapped
    heading[1, 0] = np.angle(np.exp(1j * h1))
    vx[1, 0], vy[1, 0] = -2.0 * np.cos(h1), -2.0 * np.sin(h1)  # reversing at 2 m/s
    x[1, 0], y[1, 0], valid[1, 0] = np.cumsum(np.r_[0.0, vx[1, 0, :-1] * 0.1]), 0.0, True
    x[1, 1], y[1, 1], vy[1, 1], heading[1, 1], valid[1, 1] = 0.0, 20.0 - t, -1.0, -np.pi / 2, True
    x += TINY_ORIGIN[:, None, None, 0] * valid
    y += TINY_ORIGIN[:, None, None, 1] * valid
    agent_type = np.array([[1, 1, 2, 0], [1, 3, 0, 0]], np.int8)
    length = np.array([[4.5, 4.0, 0.6, 0.0], [4.8, 1.8, 0.0, 0.0]], np.float32)
    width = np.array([[1.9, 1.8, 0.6, 0.0], [2.0, 0.7, 0.0, 0.0]], np.float32)
    track = np.array([["ego", "a", "p", ""], ["ego", "c", "", ""]], dtype=object)
    return SegmentArrays(
        segment_id=np.array(["tiny_000000", "tiny_000150"]),
        t0_ns=np.zeros(s, np.int64),
        dt_s=0.1,
        x_m=x,
        y_m=y,
        heading_rad=heading,
        vx_mps=vx,
        vy_mps=vy,
        valid=valid,
        agent_type=agent_type,
        length_m=length,
        width_m=width,
        track_id=track,
        **_map_arrays(),
        **_route_arrays(),
        **_light_arrays(k),
    )


def _map_arrays() -> dict[str, np.ndarray]:
    maps = _maps()
    width = max(sum(len(p) for _, p in m) for m in maps)
    xy = np.zeros((2, width, 2))
    kind = np.zeros((2, width), np.int8)
    poly = np.full((2, width), -1, np.int32)
    for s, m in enumerate(maps):
        start = 0
        for i, (t, pts) in enumerate(m):
            xy[s, start : start + len(pts)] = pts + TINY_ORIGIN[s]
            kind[s, start : start + len(pts)] = t
            poly[s, start : start + len(pts)] = i
            start += len(pts)
    return {"map_xy": xy, "map_type": kind, "map_polyline": poly, "map_valid": poly >= 0}


TINY_ROUTES = [
    np.array([[0.0, 0.0], [3.0, 0.0], [10.0, 0.0], [10.0, 0.0], [27.0, 0.0], [50.0, 0.0]]),
    np.array([[0.0, 0.0], [0.0, 4.0], [3.0, 8.0]]),
]
"""Local route vertices of each tiny segment (50 m straight; 4 m then a 5 m diagonal)."""


def _route_arrays() -> dict[str, np.ndarray]:
    width = max(len(r) for r in TINY_ROUTES)
    xy = np.zeros((2, width, 2))
    ok = np.zeros((2, width), bool)
    for s, r in enumerate(TINY_ROUTES):
        xy[s, : len(r)] = r + TINY_ORIGIN[s]
        ok[s, : len(r)] = True
    return {"route_xy": xy, "route_valid": ok}


def _light_arrays(k: int) -> dict[str, np.ndarray]:
    xy = np.zeros((2, 2, 2))
    xy[0] = TINY_ORIGIN[0] + np.array([[30.0, 5.0], [-10.0, -5.0]])
    state = np.zeros((2, 2, k), np.int8)
    state[0, 0] = LightState.RED
    state[0, 0, 6:] = LightState.GREEN
    state[0, 1] = LightState.YELLOW
    ok = np.array([[True, True], [False, False]])
    return {"light_xy": xy, "light_state": state, "light_valid": ok}


@pytest.fixture
def tiny() -> SegmentArrays:
    return tiny_arrays()
