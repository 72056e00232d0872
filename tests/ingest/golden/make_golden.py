"""Regenerate the golden files of the bcsac MCAP and Parquet layouts.

    .venv/bin/python tests/ingest/golden/make_golden.py

Writes, next to this script: ``tiny.mcap`` (indexed, zstd), ``tiny_unindexed_lz4.mcap`` (no
summary, lz4, shuffled messages) and ``tiny.{tracks,map,lights}.parquet``. The tests read these
files and compare them with :func:`golden_log`, so a change to either layout shows up as a failing
test; rerun this script only for a deliberate, documented format change.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from bcsac.ingest.formats import write_mcap, write_parquet
from bcsac.schema import (
    AgentType,
    LightState,
    MapFeatureType,
    RawLights,
    RawLog,
    RawMap,
    RawTracks,
)

GOLDEN_DIR = Path(__file__).resolve().parent
T0_NS = 1_700_000_000_000_000_000  # 2023-11-14T22:13:20Z
DT_NS = 66_666_667


def golden_log() -> RawLog:
    """Three tracks over four timestamps, a four-feature map and two traffic lights."""
    v, p = AgentType.VEHICLE, AgentType.PEDESTRIAN
    tracks = RawTracks(
        track_id=np.array(["ego", "car-1", "ped-7"]),
        track_type=np.array([v, v, p], np.int8),
        is_ego=np.array([True, False, False]),
        length_m=np.array([4.5, 4.2, 0.6], np.float32),
        width_m=np.array([2.0, 1.8, 0.6], np.float32),
        size_default=np.array([False, False, True]),
        # observations in canonical order: by track, then time
        track_index=np.array([0, 0, 0, 1, 1, 1, 2, 2], np.int32),
        time_ns=T0_NS + DT_NS * np.array([0, 1, 2, 0, 1, 3, 0, 2], np.int64),
        x_m=np.array([0.0, 0.1, 0.30000000000000004, 10.1, 10.3, 10.7, -3.3, -3.2]),
        y_m=np.array([0.0, 1e-300, 5e-324, 3.5, 3.5, 3.5, 7.0, 7.1]),
        heading_rad=np.array([0.0, 0.0, 0.01, 3.141592653589793, 3.14, 3.1, -1.5, -1.4]),
        vx_mps=np.array([1.5, 1.5, 1.5, -2.0, -2.0, -2.0, np.nan, 0.5]),
        vy_mps=np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, np.nan, 0.5]),
    )
    lane, edge, walk = (
        MapFeatureType.LANE_CENTERLINE,
        MapFeatureType.ROAD_EDGE,
        MapFeatureType.CROSSWALK,
    )
    raw_map = RawMap(
        feature_id=np.array([10, 11, 20, 30], np.int64),
        feature_type=np.array([lane, lane, edge, walk], np.int8),
        offsets=np.array([0, 3, 5, 10, 15], np.int64),
        points_xy=np.array(
            [
                [0, 0],
                [10, 0],
                [20, 0],
                [20, 0],
                [30, 1.25],
                [-5, -5],
                [40, -5],
                [40, 5],
                [-5, 5],
                [-5, -5],
                [12, -2],
                [14, -2],
                [14, 2],
                [12, 2],
                [12, -2],
            ],
            np.float64,
        ),  # fmt: skip
        successor_offsets=np.array([0, 1, 1, 1, 1], np.int64),
        successor_ids=np.array([11], np.int64),
    )
    lights = RawLights(
        light_id=np.array([5, 9], np.int64),
        light_xy=np.array([[19.5, -1.0], [19.5, 1.0]]),
        lane_id=np.array([10, -1], np.int64),
        light_index=np.array([0, 1, 0, 1], np.int32),
        time_ns=T0_NS + DT_NS * np.array([0, 0, 1, 1], np.int64),
        state=np.array(
            [LightState.RED, LightState.GREEN, LightState.GREEN, LightState.UNKNOWN], np.int8
        ),
    )
    return RawLog(
        log_id="golden-1",
        vehicle_id="veh-7",
        day="2023-11-14",
        tracks=tracks,
        map=raw_map,
        lights=lights,
    )


def main() -> None:
    log = golden_log()
    write_mcap(log, GOLDEN_DIR / "tiny.mcap")
    write_mcap(
        log,
        GOLDEN_DIR / "tiny_unindexed_lz4.mcap",
        indexed=False,
        compression="lz4",
        shuffle_seed=3,
    )
    paths = write_parquet([log], GOLDEN_DIR / "tiny")
    for path in [GOLDEN_DIR / "tiny.mcap", GOLDEN_DIR / "tiny_unindexed_lz4.mcap", *paths]:
        logging.info("wrote %s (%d bytes)", path.name, path.stat().st_size)


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    main()
