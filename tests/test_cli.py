"""Every command through typer's CliRunner: exit codes, JSON output, error messages."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from bcsac.cli import app
from tests.logs import write_mcap_logs

runner = CliRunner()


@pytest.fixture
def logs_dir(tmp_path: Path) -> Path:
    root = write_mcap_logs(tmp_path / "logs", 3, duration_s=30.0)
    (root / "junk.bin").write_bytes(b"\x00\x01 not a log")
    return root


def test_help_lists_every_command() -> None:
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for cmd in ("synth", "ingest", "infer-actions", "info", "validate"):
        assert cmd in result.output


def test_ingest_info_validate_json(logs_dir: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    result = runner.invoke(app, ["ingest", str(logs_dir), "--out", str(ds), "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert sum(summary["segments"].values()) == 9
    assert [r["path"] for r in summary["rejects"]] == ["junk.bin"]
    info = json.loads(runner.invoke(app, ["info", str(ds), "--json"]).stdout)
    assert info["splits"]["train"]["segments"] + info["splits"]["test"]["segments"] == 9
    assert info["rejects"][0]["path"] == "junk.bin"
    check = runner.invoke(app, ["validate", str(ds), "--json"])
    assert check.exit_code == 0 and json.loads(check.stdout)["ok"] is True
    again = json.loads(
        runner.invoke(app, ["ingest", str(logs_dir), "--out", str(ds), "--json"]).stdout
    )
    assert again["up_to_date"] is True


def test_ingest_strict_exits_1_on_rejects(logs_dir: Path, tmp_path: Path) -> None:
    result = runner.invoke(
        app, ["ingest", str(logs_dir), "--out", str(tmp_path / "ds"), "--strict"]
    )
    assert result.exit_code == 1
    assert "junk.bin" in result.output


def test_ingest_set_override_and_bad_field(logs_dir: Path, tmp_path: Path) -> None:
    ok = runner.invoke(
        app, ["ingest", str(logs_dir), "-o", str(tmp_path / "a"), "--set", "max_agents=2"]
    )
    assert ok.exit_code == 0, ok.output
    bad = runner.invoke(
        app, ["ingest", str(logs_dir), "-o", str(tmp_path / "b"), "--set", "nope=1"]
    )
    assert bad.exit_code == 2 and "no field 'nope'" in bad.output


def test_ingest_config_file(logs_dir: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "bcsac.toml"
    cfg.write_text("[ingest]\nmax_agents = 3\nstride_steps = 75\n")
    ds = tmp_path / "ds"
    result = runner.invoke(
        app, ["ingest", str(logs_dir), "-o", str(ds), "--config", str(cfg), "--json"]
    )
    assert result.exit_code == 0, result.output
    assert sum(json.loads(result.stdout)["segments"].values()) == 3 * 5


def test_missing_paths_give_clear_errors(tmp_path: Path) -> None:
    r = runner.invoke(app, ["ingest", str(tmp_path / "nope"), "--out", str(tmp_path / "ds")])
    assert r.exit_code == 2 and "does not exist" in r.output
    r = runner.invoke(app, ["info", str(tmp_path)])
    assert r.exit_code == 2 and "not a bcsac dataset" in r.output
    r = runner.invoke(app, ["validate", str(tmp_path)])
    assert r.exit_code == 2


def test_validate_catches_a_corrupted_file(logs_dir: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    runner.invoke(app, ["ingest", str(logs_dir), "--out", str(ds)])
    part = next((ds / "agents").rglob("*.parquet"))
    part.write_bytes(part.read_bytes()[:-20] + b"\x00" * 20)
    result = runner.invoke(app, ["validate", str(ds)])
    assert result.exit_code == 1 and "checksum" in result.output


def test_help_teaches_config_fields() -> None:
    for cmd, field in (
        ("ingest", "max_agents"),
        ("synth", "hazard_rate_per_min"),
        ("infer-actions", "min_valid_steps"),
    ):
        result = runner.invoke(app, [cmd, "--help"], terminal_width=200)
        assert result.exit_code == 0
        assert field in result.output and "Example" in result.output


@pytest.fixture
def ingested(logs_dir: Path, tmp_path: Path) -> Path:
    ds = tmp_path / "ds"
    assert runner.invoke(app, ["ingest", str(logs_dir), "--out", str(ds)]).exit_code == 0
    return ds


def test_infer_actions_table_json_and_info(ingested: Path) -> None:
    ds = str(ingested)
    result = runner.invoke(app, ["infer-actions", ds, "--agents", "vehicles"], terminal_width=120)
    assert result.exit_code == 0, result.output
    for label in ("replay drift p95 (m)", "corner RMSE p50 (m)", "actions at a bound", "others"):
        assert label in result.stdout
    again = runner.invoke(app, ["infer-actions", ds, "--agents", "vehicles", "--json"])
    summary = json.loads(again.stdout)
    assert summary["up_to_date"] is True and sum(summary["rows"].values()) == 9 * 6
    ego = summary["quality"]["groups"]["ego"]
    assert ego["tracks"] == 9 and ego["replay_drift_p95_m"] < 0.2
    info = runner.invoke(app, ["info", ds], terminal_width=120)
    assert info.exit_code == 0 and "actions quality" in info.stdout
    assert "replay drift max (m)" in info.stdout
    data = json.loads(runner.invoke(app, ["info", ds, "--json"]).stdout)
    assert data["quality"]["actions"] == summary["quality"]
    assert data["tables"]["actions"] == summary["rows"]
    check = runner.invoke(app, ["validate", ds])
    assert check.exit_code == 0, check.output


def test_infer_actions_config_file_and_set(ingested: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "bcsac.toml"
    cfg.write_text('[infer_actions]\nmode = "per-step"\n')
    args = ["infer-actions", str(ingested), "--config", str(cfg), "--set", "agents=vehicles"]
    result = runner.invoke(app, [*args, "--json"])
    assert result.exit_code == 0, result.output
    quality = json.loads(result.stdout)["quality"]
    assert (quality["mode"], quality["agents"]) == ("per-step", "vehicles")


def test_infer_actions_bad_options_exit_2(ingested: Path, tmp_path: Path) -> None:
    ds = str(ingested)
    for args, message in (
        (["--mode", "fast"], "mode must be one of smooth, per-step"),
        (["--agents", "everyone"], "agents must be one of ego, vehicles"),
        (["--engine", "spark"], "unknown engine"),
        (["--workers", "0"], "workers must be at least 1"),
        (["--set", "nope=1"], "no field 'nope'"),
    ):
        result = runner.invoke(app, ["infer-actions", ds, *args])
        assert result.exit_code == 2 and message in result.output, (args, result.output)
    missing = runner.invoke(app, ["infer-actions", str(tmp_path / "nope")])
    assert missing.exit_code == 2 and "does not exist" in missing.output
    assert not (ingested / "actions").exists()
