"""Segment selection (ids, buckets, splits) and the checks ``bcsac simulate`` runs first."""

from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow as pa
import pytest
import torch

from bcsac.datasets.io import read_manifest, write_json_atomic, write_part_file
from bcsac.device import check_device, cpu_threads
from bcsac.sim.pipeline import check_policies, plan_simulation
from bcsac.sim.selection import bucket_members, find_split, select_segments, split_segment_ids


def test_select_segments(sim_ds: Path) -> None:
    ids = split_segment_ids(sim_ds, "train")
    assert ids == sorted(ids) and len(ids) == 4
    assert select_segments(sim_ds, "train") == ids
    assert select_segments(sim_ds, "train", [ids[3], ids[0]]) == [ids[3], ids[0]]
    with pytest.raises(ValueError, match=r"3 segment id\(s\) not in split 'test'.*_000000, x, y$"):
        select_segments(sim_ds, "test", [ids[0], "x", "y"])
    with pytest.raises(ValueError, match="not both"):
        select_segments(sim_ds, "train", ids, "top10")
    assert find_split(sim_ds, split_segment_ids(sim_ds, "test")[1]) == "test"
    with pytest.raises(ValueError, match="in no split"):
        find_split(sim_ds, "x")


def test_bucket_members_from_an_unsplit_table(sim_ds: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(sim_ds, ds)
    with pytest.raises(ValueError, match="run `bcsac bucket"):
        bucket_members(ds, "train", "top10")
    train, test = split_segment_ids(ds, "train"), split_segment_ids(ds, "test")
    rows = [(train[2], "top10"), (test[0], "top10"), (train[0], "top50"), (train[2], "top50")]
    table = pa.table({"segment_id": [r[0] for r in rows], "bucket": [r[1] for r in rows]})
    (ds / "buckets").mkdir()
    record = {
        **write_part_file(table, ds / "buckets" / "all.parquet"),
        "path": "buckets/all.parquet",
    }
    manifest = read_manifest(ds)
    manifest["tables"]["buckets"] = {"files": [record]}  # no split: members of both splits
    write_json_atomic(ds / "manifest.json", manifest)
    assert bucket_members(ds, "train", "top10") == [train[2]]
    assert bucket_members(ds, "test", "top10") == [test[0]]
    assert bucket_members(ds, "train", "top50") == [train[0], train[2]]
    with pytest.raises(ValueError, match=r"no test segment .* 'top50' \(buckets: top10, top50\)"):
        bucket_members(ds, "test", "top50")


def test_checks(sim_ds: Path) -> None:
    assert check_policies(["idm", "expert", "idm"]) == ("idm", "expert")
    with pytest.raises(ValueError, match="unknown policy 'fast'"):
        check_policies(["idm", "fast"])
    assert check_device("cpu") == "cpu"
    with pytest.raises(ValueError, match="unknown device"):
        check_device("gpu0")
    plan = plan_simulation(sim_ds, ["const-vel"], "test", batch_size=1)
    assert plan.segment_ids == split_segment_ids(sim_ds, "test") and plan.policies == ("const-vel",)


def test_cpu_threads_are_restored(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    before = torch.get_num_threads()
    with cpu_threads("cpu") as n:
        assert n == torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with cpu_threads("cpu", 2) as n:
        assert n == 2
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    with cpu_threads("cpu") as n:
        assert n == before  # the user's setting wins
    with pytest.raises(ValueError, match="at least 1"), cpu_threads("cpu", 0):
        pass
    assert torch.get_num_threads() == before


def test_auto_device_is_cuda_only_with_a_gpu() -> None:
    import torch

    from bcsac.device import check_device

    assert check_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    assert check_device("cpu") == "cpu"
