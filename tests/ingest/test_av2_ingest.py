"""The real Argoverse 2 sample ingests into one segment that matches the source to < 1 cm."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from bcsac.datasets import load_segments, read_manifest
from bcsac.ingest.pipeline import ingest
from bcsac.ingest.resample import interpolate_track


def test_av2_sample_one_segment_within_1cm_of_source(av2_dir: Path, tmp_path: Path) -> None:
    report = ingest(av2_dir, tmp_path / "ds")
    assert report.manifest["rejects"] == []
    split = "train" if report.manifest["splits"]["train"]["segments"] else "test"
    assert sum(s["segments"] for s in report.manifest["splits"].values()) == 1
    seg = load_segments(tmp_path / "ds", split)
    assert seg.num_segments == 1 and seg.valid[0, 0].all()
    src = (
        pl.read_parquet(next(av2_dir.glob("scenario_*.parquet")))
        .filter(pl.col("track_id") == "AV")
        .sort("timestep")
    )
    t_src = src["timestep"].to_numpy() * 0.1
    t_seg = np.arange(seg.x_m.shape[-1]) * seg.dt_s
    inside = t_src <= t_seg[-1] + 1e-9
    x = interpolate_track(t_seg, seg.x_m[0, 0], t_src[inside])
    y = interpolate_track(t_seg, seg.y_m[0, 0], t_src[inside])
    err = np.hypot(
        x - src["position_x"].to_numpy()[inside], y - src["position_y"].to_numpy()[inside]
    )
    assert inside.sum() == 101
    assert err.max() < 0.01, f"max ego position error {err.max():.4f} m"
    assert read_manifest(tmp_path / "ds")["sources"][0]["format"] == "av2"
    assert seg.map_valid.any() and (seg.map_type[seg.map_valid] == 2).any()  # road edges kept
