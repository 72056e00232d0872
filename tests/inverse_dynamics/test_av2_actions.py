"""The real Argoverse 2 sample: the fitted ego actions replay open loop within 0.2 m (p95)."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from bcsac.cli import app
from bcsac.datasets.inspect import validate_dataset
from bcsac.ingest.pipeline import ingest
from bcsac.inverse_dynamics.pipeline import infer_actions


def test_av2_ego_replay_drift_p95_below_20cm(av2_dir: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    ingest(av2_dir, ds)
    report = infer_actions(ds)  # defaults: smooth, ego
    assert report.summary["rejects"] == [] and sum(report.rows.values()) == 1
    result = CliRunner().invoke(app, ["info", str(ds), "--json"])
    assert result.exit_code == 0, result.output
    ego = json.loads(result.stdout)["quality"]["actions"]["groups"]["ego"]
    print(f"AV2 ego replay drift p95 {ego['replay_drift_p95_m']:.4f} m")
    assert ego["tracks"] == 1 and ego["actions"] == 150
    assert ego["replay_drift_p95_m"] < 0.2, ego
    assert validate_dataset(ds) == []
