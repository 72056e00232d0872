"""Hand-built logs with known motion, shared by tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bcsac.ingest.formats import write_mcap
from bcsac.schema import RawLog, RawMap, RawTracks

T0_NS = 1_767_225_600_000_000_000  # 2026-01-01T00:00:00Z


def make_log(
    rate_hz: float = 10.0,
    duration_s: float = 25.0,
    n_agents: int = 5,
    log_id: str = "L1",
    vehicle_id: str = "veh-1",
    day: str = "2026-01-01",
) -> RawLog:
    """Ego drives +x at 10 m/s with a gentle sine in y; agent j is offset by (5j, 3j)."""
    t = np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz)
    n, k = t.shape[0], n_agents + 1
    idx = np.repeat(np.arange(k), n)
    tt = np.tile(t, k)
    x = 10.0 * tt + 5.0 * idx
    y = np.sin(tt) + 3.0 * idx
    tracks = RawTracks(
        track_id=np.array(["ego"] + [f"a{i}" for i in range(n_agents)]),
        track_type=np.ones(k, np.int8),
        is_ego=np.arange(k) == 0,
        length_m=np.full(k, 4.5, np.float32),
        width_m=np.full(k, 1.9, np.float32),
        size_default=np.zeros(k, bool),
        track_index=idx.astype(np.int32),
        time_ns=T0_NS + np.round(tt * 1e9).astype(np.int64),
        x_m=x,
        y_m=y,
        heading_rad=np.arctan2(np.cos(tt), 10.0),
        vx_mps=np.full(n * k, 10.0),
        vy_mps=np.cos(tt),
    )
    lane = np.stack([np.linspace(-50.0, 400.0, 226), np.zeros(226)], axis=1)
    edge = lane[::-1] + [0.0, 8.0]
    raw_map = RawMap(
        feature_id=np.array([7, 8, 9]),
        feature_type=np.array([1, 1, 2], np.int8),
        offsets=np.array([0, 100, 226, 452]),
        points_xy=np.concatenate([lane, edge]),
        successor_offsets=np.array([0, 1, 1, 1]),
        successor_ids=np.array([8]),
    )
    return RawLog(log_id=log_id, vehicle_id=vehicle_id, day=day, tracks=tracks, map=raw_map)


def write_mcap_logs(root: Path, n: int, duration_s: float, file_prefix: str = "L") -> Path:
    """Create folder ``root`` holding ``n`` :func:`make_log` logs ``L0, L1, ...`` (vehicles
    ``veh-0, veh-1, ...``) as ``<file_prefix><i>.mcap``; returns ``root``."""
    root.mkdir()
    for i in range(n):
        log = make_log(log_id=f"L{i}", vehicle_id=f"veh-{i}", duration_s=duration_s)
        write_mcap(log, root / f"{file_prefix}{i}.mcap")
    return root
