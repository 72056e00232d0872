"""Scenes from a dataset folder: read a split's arrays and ego actions, build scene batches.

The reading side of :mod:`bcsac.sim.build` (which only assembles arrays into a
:class:`~bcsac.sim.scene.Scene`):

>>> scene = load_scenes("DS", "train")          # doctest: +SKIP
>>> scene.ego_log.shape                          # (B, 151, 4)
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import torch

from bcsac.datasets.api import SegmentArrays, load_segments, read_table
from bcsac.datasets.io import read_manifest
from bcsac.errors import RequestError
from bcsac.sim.build import build_scenes, select_segments
from bcsac.sim.config import ObservationConfig, SimConfig
from bcsac.sim.scene import Scene

ACTION_COLUMNS = [
    "segment_id",
    "agent_index",
    "s0_x_m",
    "s0_y_m",
    "s0_heading_rad",
    "s0_speed_mps",
    "steer_rad",
    "accel_mps2",
]
"""Columns of the ``actions`` table the simulator reads (ego rows: ``agent_index == 0``)."""


def read_ego_actions(ds: Path | str, split: str) -> pa.Table | None:
    """The ego rows of the ``actions`` table of ``split`` (None when the dataset has none)."""
    if "actions" not in read_manifest(Path(ds)).get("tables", {}):
        return None
    table = read_table(ds, "actions", split, columns=ACTION_COLUMNS)
    return table.filter(pc.equal(table["agent_index"], 0))


def read_split(
    ds: Path | str, split: str, segment_ids: list[str] | None = None
) -> tuple[SegmentArrays, pa.Table | None, list[str]]:
    """The split's arrays, its ego ``actions`` rows (None without the table) and the segment ids
    to use (``segment_ids``, default every one), read once; RequestError names the ids that are
    not in the split."""
    arrays = load_segments(ds, split)
    ids = arrays.segment_id.tolist() if segment_ids is None else list(segment_ids)
    select_segments(arrays, ids, f"split {split!r} of {ds}")  # unknown ids fail here
    return arrays, read_ego_actions(ds, split), ids


def load_scenes(
    ds: Path | str,
    split: str = "train",
    segment_ids: list[str] | None = None,
    cfg: SimConfig | None = None,
    obs_cfg: ObservationConfig | None = None,
    device: torch.device | str = "cpu",
) -> Scene:
    """The segments ``segment_ids`` (in that order; default every one, sorted) of ``split`` in
    dataset ``ds`` as one Scene, with the ego's fitted actions when the dataset has them.

    RequestError names the ids that are not in the split.
    """
    arrays = load_segments(ds, split)
    if segment_ids is not None:
        arrays = select_segments(arrays, list(segment_ids), f"split {split!r} of {ds}")
    return build_scenes(arrays, read_ego_actions(ds, split), cfg, device, obs_cfg=obs_cfg)


def iter_scene_batches(
    ds: Path | str,
    split: str = "train",
    batch_size: int = 256,
    segment_ids: list[str] | None = None,
    cfg: SimConfig | None = None,
    obs_cfg: ObservationConfig | None = None,
    device: torch.device | str = "cpu",
) -> Iterator[Scene]:
    """:func:`load_scenes` in batches of at most ``batch_size`` segments, in order.

    The split's numpy arrays are read once; each batch's tensors and spatial index are built
    when it is reached, so device memory holds one batch at a time.
    """
    if batch_size < 1:
        raise RequestError(f"batch_size must be at least 1, not {batch_size}")
    arrays, actions, ids = read_split(ds, split, segment_ids)  # unknown ids fail before any batch
    for start in range(0, len(ids), batch_size):
        batch = select_segments(arrays, ids[start : start + batch_size])
        yield build_scenes(batch, actions, cfg, device, obs_cfg=obs_cfg)
