"""CliRunner tests of ``bcsac difficulty label|import-labels|train|features|score`` and
``bcsac bucket``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from bcsac.cli import app
from bcsac.datasets.api import read_table
from bcsac.ingest.pipeline import ingest
from bcsac.synth import SynthConfig
from bcsac.synth.corpus import write_corpus

runner = CliRunner()


@pytest.fixture(scope="module")
def hazard_ds(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("difficulty-cli")
    write_corpus(
        root / "logs", SynthConfig(seed=2, num_logs=6, minutes=1.0, hazard_rate_per_min=8), "mcap"
    )
    ingest(root / "logs", root / "ds")
    return root / "ds"


def _json(args: list[str]) -> object:
    result = runner.invoke(app, args + ["--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_label_train_score_bucket(hazard_ds: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(hazard_ds, ds)
    # each stage refuses to run before the one it needs
    result = runner.invoke(app, ["difficulty", "train", str(ds)])
    assert result.exit_code == 2 and "label" in result.output
    assert runner.invoke(app, ["bucket", str(ds)]).exit_code == 2
    labels = _json(["difficulty", "label", str(ds), "--planner", "const-vel"])
    assert isinstance(labels, dict) and labels["splits"]["train"]["segments"] > 0
    again = _json(["difficulty", "label", str(ds), "--planner", "const-vel"])
    assert isinstance(again, dict) and again["up_to_date"]
    metrics = _json(["difficulty", "train", str(ds), "--set", "max_epochs=20"])
    assert isinstance(metrics, dict) and {"roc_auc", "pr_auc", "ece", "base_rate"} <= set(metrics)
    assert (ds / "models" / "difficulty.pt").is_file()
    feats = _json(["difficulty", "features", str(ds), "--workers", "2"])
    assert isinstance(feats, dict) and feats["up_to_date"]  # train computed and cached them
    scored = _json(["difficulty", "score", str(ds), "--workers", "2"])
    assert isinstance(scored, dict) and sum(scored["rows"].values()) > 0
    rows = _json(["bucket", str(ds), "--top", "5"])
    assert isinstance(rows, list)
    assert {r["bucket"] for r in rows} >= {"top1", "top5", "top10", "top50", "all"}
    table = runner.invoke(app, ["bucket", str(ds)])
    assert table.exit_code == 0 and "top10" in table.stdout
    assert (ds / "plots" / "buckets.png").is_file()
    sim = runner.invoke(app, ["simulate", str(ds), "--policy", "idm", "--bucket", "top50"])
    assert sim.exit_code == 0, sim.output


def test_import_labels_win(hazard_ds: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(hazard_ds, ds)
    ids = read_table(ds, "segments", "train", columns=["segment_id"])["segment_id"].to_pylist()
    path = tmp_path / "mine.parquet"
    pq.write_table(pa.table({"segment_id": ids[:3], "label": [1, 1, 1]}), path)
    report = _json(["difficulty", "import-labels", str(ds), str(path)])
    assert isinstance(report, dict) and report["splits"]["train"]["user_labels"] == 3
    labels = read_table(ds, "difficulty_labels", "train").to_pylist()
    mine = {r["segment_id"]: r for r in labels if r["segment_id"] in ids[:3]}
    assert all(r["label"] == 1 and r["source"] == "user" for r in mine.values())
    missing = runner.invoke(app, ["difficulty", "import-labels", str(ds), str(tmp_path / "no")])
    assert missing.exit_code == 2


def test_difficulty_help_lists_the_config() -> None:
    result = runner.invoke(app, ["difficulty", "label", "--help"])
    assert (
        result.exit_code == 0
        and "planner" in result.stdout
        and "label_near_miss_m" in result.stdout
    )
