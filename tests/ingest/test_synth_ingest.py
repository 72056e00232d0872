"""Ingest of synthetic logs: format independence and rate independence."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from bcsac.datasets import load_segments, read_table
from bcsac.ingest.pipeline import ingest
from bcsac.schema import INGEST_TABLES
from bcsac.synth import SynthConfig
from bcsac.synth.corpus import write_corpus


def _tables(ds: Path) -> dict[str, pa.Table]:
    out = {}
    for name in INGEST_TABLES:
        for split in ("train", "test"):
            t = read_table(ds, name, split)
            sort = [("segment_id", "ascending")] + (
                [("agent_index", "ascending")] if "agent_index" in t.column_names else []
            )
            out[f"{name}/{split}"] = t.drop_columns(
                ["source_format"] if name == "segments" else []
            ).sort_by(sort)
    return out


def test_mcap_and_parquet_renderings_give_identical_segments(tmp_path: Path) -> None:
    cfg = SynthConfig(seed=5, num_logs=3, minutes=0.4)
    write_corpus(tmp_path / "mcap", cfg, "mcap")
    write_corpus(tmp_path / "parquet", cfg, "parquet")
    a = ingest(tmp_path / "mcap", tmp_path / "ds_mcap")
    b = ingest(tmp_path / "parquet", tmp_path / "ds_parquet")
    assert a.manifest["rejects"] == [] and b.manifest["rejects"] == []
    assert sum(s["segments"] for s in a.manifest["splits"].values()) >= 3
    ta, tb = _tables(tmp_path / "ds_mcap"), _tables(tmp_path / "ds_parquet")
    for key in ta:
        assert ta[key].equals(tb[key]), key


def test_10hz_and_20hz_renderings_agree_within_5cm(tmp_path: Path) -> None:
    base = SynthConfig(seed=2, num_logs=2, minutes=0.4, position_noise_m=0.0, heading_noise_rad=0.0)
    for rate in (10.0, 20.0):
        write_corpus(
            tmp_path / f"r{rate:g}", SynthConfig(**{**base.__dict__, "rate_hz": rate}), "mcap"
        )
        ingest(tmp_path / f"r{rate:g}", tmp_path / f"ds{rate:g}")
    for split in ("train", "test"):
        s10 = load_segments(tmp_path / "ds10", split)
        s20 = load_segments(tmp_path / "ds20", split)
        assert s10.segment_id.tolist() == s20.segment_id.tolist()
        if not s10.num_segments:
            continue
        err = np.hypot(s10.x_m[:, 0] - s20.x_m[:, 0], s10.y_m[:, 0] - s20.y_m[:, 0])
        assert err.max() < 0.05, f"ego positions differ by up to {err.max():.3f} m"


def test_irregular_jittered_rendering_agrees_with_regular_within_5cm(tmp_path: Path) -> None:
    base = SynthConfig(seed=4, num_logs=1, minutes=0.4, position_noise_m=0.0, heading_noise_rad=0.0)
    jitter = SynthConfig(**{**base.__dict__, "rate_hz": 12.0, "time_jitter_s": 0.02})
    write_corpus(tmp_path / "regular", base, "parquet")
    write_corpus(tmp_path / "jitter", jitter, "parquet")
    ingest(tmp_path / "regular", tmp_path / "ds_regular")
    report = ingest(tmp_path / "jitter", tmp_path / "ds_jitter")
    split = "train" if report.manifest["splits"]["train"]["segments"] else "test"
    a = load_segments(tmp_path / "ds_regular", split)
    b = load_segments(tmp_path / "ds_jitter", split)
    assert a.num_segments == b.num_segments >= 1
    # the jittered log starts at a slightly different time: compare on common time stamps
    t_a = a.t0_ns[0] + np.round(np.arange(151) * 1e9 / 15).astype(np.int64)
    t_b = b.t0_ns[0] + np.round(np.arange(151) * 1e9 / 15).astype(np.int64)
    xb = np.interp(t_a, t_b, b.x_m[0, 0])
    yb = np.interp(t_a, t_b, b.y_m[0, 0])
    inside = (t_a >= t_b[0]) & (t_a <= t_b[-1])
    err = np.hypot(a.x_m[0, 0][inside] - xb[inside], a.y_m[0, 0][inside] - yb[inside])
    assert err.max() < 0.05, f"ego positions differ by up to {err.max():.3f} m"
