"""The stage runner gives the same results in-process, in a process pool and on Ray."""

from __future__ import annotations

from pathlib import Path

import pytest

from bcsac.ingest.config import IngestConfig
from bcsac.ingest.formats import write_mcap
from bcsac.ingest.pipeline import ingest
from bcsac.runner import map_shards
from tests.logs import make_log


def _square(x: int) -> int:
    return x * x


def test_local_pool_keeps_order_and_reports_each() -> None:
    seen: list[int] = []
    out = map_shards(_square, list(range(6)), workers=2, on_done=lambda i, r: seen.append(i))
    assert out == [0, 1, 4, 9, 16, 25]
    assert sorted(seen) == list(range(6))


def test_unknown_engine_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown engine"):
        map_shards(_square, [1], engine="spark")


def _corpus(root: Path) -> Path:
    root.mkdir()
    for i in range(4):
        write_mcap(
            make_log(log_id=f"L{i}", vehicle_id=f"veh-{i}", duration_s=21.0), root / f"{i}.mcap"
        )
    return root


def test_workers_2_gives_the_same_dataset(tmp_path: Path) -> None:
    src = _corpus(tmp_path / "in")
    cfg = IngestConfig(shard_target_bytes=1)
    one = ingest(src, tmp_path / "one", cfg, workers=1)
    two = ingest(src, tmp_path / "two", cfg, workers=2)
    assert one.manifest == two.manifest


@pytest.mark.ray
def test_ray_engine_gives_the_same_dataset(tmp_path: Path) -> None:
    ray = pytest.importorskip("ray")
    src = _corpus(tmp_path / "in")
    cfg = IngestConfig(shard_target_bytes=1)
    local = ingest(src, tmp_path / "local", cfg)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        on_ray = ingest(src, tmp_path / "ray", cfg, workers=2, engine="ray")
    finally:
        ray.shutdown()
    assert on_ray.manifest == local.manifest
