"""The CLI's config precedence (defaults < TOML < --set < given flags) for every command that
takes ``--config``, its error policy (user errors exit 2, bugs keep their traceback and exit 1),
``--version`` and the pipeline order of ``bcsac --help``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from bcsac.cli import app
from bcsac.cli.app import PIPELINE_ORDER
from bcsac.config import tomllib
from bcsac.difficulty.config import DifficultyConfig
from bcsac.errors import DataError
from bcsac.ingest.config import IngestConfig
from bcsac.inverse_dynamics.config import InverseDynamicsConfig
from bcsac.sim.config import SimConfig
from bcsac.synth.config import SynthConfig
from bcsac.training.config import TrainConfig

runner = CliRunner()


class _Captured(Exception):
    """Raised by a stand-in stage once it has seen the config the CLI resolved."""


def _capture(monkeypatch: pytest.MonkeyPatch, target: str, cls: type) -> dict[str, Any]:
    """Replace the stage function ``target`` by one that records its ``cls`` argument."""
    seen: dict[str, Any] = {}

    def stand_in(*args: Any, **kwargs: Any) -> None:
        seen["cfg"] = next(a for a in (*args, *kwargs.values()) if isinstance(a, cls))
        raise _Captured

    monkeypatch.setattr(target, stand_in)
    return seen


# (command line before the options, config class, TOML table, field, TOML value, the flag,
#  the flag's value as typed and as the config holds it, the stage function the command calls)
FLAGGED = [
    pytest.param(
        ["synth", "OUT"], SynthConfig, "synth", "num_logs", 3, "--logs", "5", 5,
        "bcsac.synth.corpus.write_corpus", id="synth",
    ),
    pytest.param(
        ["infer-actions", "DS"], InverseDynamicsConfig, "infer_actions", "mode", '"per-step"',
        "--mode", "smooth", "smooth", "bcsac.inverse_dynamics.pipeline.infer_actions",
        id="infer-actions",
    ),
    pytest.param(
        ["simulate", "DS"], SimConfig, "sim", "agents", '"idm"', "--agents", "log", "log",
        "bcsac.sim.pipeline.plan_simulation", id="simulate",
    ),
    pytest.param(
        ["render", "DS", "seg_000000", "--out", "OUT/x.png"], SimConfig, "sim", "agents", '"idm"',
        "--agents", "log", "log", "bcsac.sim.pipeline.render_segment", id="render",
    ),
    pytest.param(
        ["difficulty", "label", "DS"], DifficultyConfig, "difficulty", "planner", '"const-vel"',
        "--planner", "idm", "idm", "bcsac.difficulty.pipeline.label", id="difficulty-label",
    ),
    pytest.param(
        ["train", "DS", "--out", "OUT/run"], TrainConfig, "train", "steps", 5000, "--steps", "7",
        7, "bcsac.training.trainer.train", id="train",
    ),
]  # fmt: skip


def _args(tmp_path: Path, head: list[str]) -> list[str]:
    return [a.replace("OUT", str(tmp_path / "out")).replace("DS", str(tmp_path)) for a in head]


def _toml(tmp_path: Path, table: str, body: str) -> Path:
    path = tmp_path / "bcsac.toml"
    path.write_text(f"[{table}]\n{body}\n")
    return path


def _resolved(monkeypatch: pytest.MonkeyPatch, target: str, cls: type, args: list[str]) -> Any:
    seen = _capture(monkeypatch, target, cls)
    result = runner.invoke(app, args)
    assert isinstance(result.exception, _Captured), result.output
    return seen["cfg"]


@pytest.mark.parametrize(
    ("head", "cls", "table", "field", "toml", "flag", "typed", "value", "target"), FLAGGED
)
def test_a_flag_left_out_keeps_the_toml_value_and_a_given_flag_wins(
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
    head: list[str],
    cls: type,
    table: str,
    field: str,
    toml: Any,
    flag: str,
    typed: str,
    value: Any,
    target: str,
) -> None:
    cfg_file = str(_toml(tmp_path, table, f"{field} = {toml}"))
    from_toml = _resolved(monkeypatch, target, cls, [*_args(tmp_path, head), "--config", cfg_file])
    in_toml = tomllib.loads(f"x = {toml}")["x"]
    assert in_toml != getattr(cls(), field)
    assert getattr(from_toml, field) == in_toml  # the TOML's value, not the flag's default
    args = [*_args(tmp_path, head), "--config", cfg_file, flag, typed]
    assert getattr(_resolved(monkeypatch, target, cls, args), field) == value
    with_set = [*args, "--set", f"{field}={in_toml}"]  # a flag given also wins over --set
    assert getattr(_resolved(monkeypatch, target, cls, with_set), field) == value


# commands with --config but no flag that sets a field: --set wins over the TOML
UNFLAGGED = [
    pytest.param(["ingest", "DS", "--out", "OUT"], IngestConfig, "ingest", "max_agents",
                 "bcsac.ingest.pipeline.ingest", id="ingest"),
    pytest.param(["difficulty", "train", "DS"], DifficultyConfig, "difficulty", "seed",
                 "bcsac.difficulty.pipeline.train", id="difficulty-train"),
    pytest.param(["difficulty", "features", "DS"], DifficultyConfig, "difficulty", "seed",
                 "bcsac.difficulty.pipeline.features", id="difficulty-features"),
    pytest.param(["difficulty", "import-labels", "DS", "DS/bcsac.toml"], DifficultyConfig,
                 "difficulty", "seed", "bcsac.difficulty.pipeline.label", id="import-labels"),
]  # fmt: skip


@pytest.mark.parametrize(("head", "cls", "table", "field", "target"), UNFLAGGED)
def test_set_wins_over_the_toml(
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
    head: list[str],
    cls: type,
    table: str,
    field: str,
    target: str,
) -> None:
    default = getattr(cls(), field)
    cfg_file = str(_toml(tmp_path, table, f"{field} = {default + 3}"))
    args = [*_args(tmp_path, head), "--config", cfg_file]
    assert getattr(_resolved(monkeypatch, target, cls, args), field) == default + 3
    with_set = [*args, "--set", f"{field}={default + 5}"]
    assert getattr(_resolved(monkeypatch, target, cls, with_set), field) == default + 5


def test_synth_bad_set_and_bad_toml_are_exit_2_with_a_message(tmp_path: Path) -> None:
    result = runner.invoke(app, ["synth", str(tmp_path / "logs"), "--set", "nope=1"])
    assert result.exit_code == 2
    assert "SynthConfig has no field 'nope'" in result.output
    bad = tmp_path / "bad.toml"
    bad.write_text("[synth\n")
    result = runner.invoke(app, ["synth", str(tmp_path / "logs"), "--config", str(bad)])
    assert result.exit_code == 2
    assert "is not valid TOML" in result.output
    missing = runner.invoke(app, ["synth", str(tmp_path / "l"), "--config", str(tmp_path / "n")])
    assert missing.exit_code == 2
    assert "does not exist" in missing.output
    assert not (tmp_path / "logs").exists()


def _raise(exc: Exception) -> Any:
    def stand_in(*args: Any, **kwargs: Any) -> None:
        raise exc

    return stand_in


def test_a_user_error_is_exit_2_and_v_adds_its_traceback(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr("bcsac.training.trainer.train", _raise(DataError("no actions table")))
    args = ["train", str(tmp_path), "--out", str(tmp_path / "run")]
    plain = runner.invoke(app, args)
    assert plain.exit_code == 2
    assert "error: no actions table" in plain.output
    assert "Traceback" not in plain.output
    verbose = runner.invoke(app, ["-v", *args])
    assert verbose.exit_code == 2
    assert "Traceback" in verbose.output
    assert "no actions table" in verbose.output


def test_an_unexpected_exception_keeps_its_traceback_and_exits_1(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    bug = ValueError("an internal invariant broke")  # not a UserError: a bug, not a bad request
    monkeypatch.setattr("bcsac.training.trainer.train", _raise(bug))
    result = runner.invoke(app, ["train", str(tmp_path), "--out", str(tmp_path / "run")])
    assert result.exit_code == 1
    assert result.exception is bug
    assert result.exc_info is not None and result.exc_info[2] is not None


def test_a_bug_prints_its_traceback_from_the_installed_command(tmp_path: Path) -> None:
    code = (
        "import bcsac.synth.corpus as corpus\n"
        "def broken(*args, **kwargs):\n"
        "    raise RuntimeError('a bug in write_corpus')\n"
        "corpus.write_corpus = broken\n"
        "from bcsac.cli import app\n"
        "app()\n"
    )
    args = [sys.executable, "-c", code, "synth", str(tmp_path / "logs"), "--logs", "1"]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert "Traceback" in proc.stderr
    assert "a bug in write_corpus" in proc.stderr


def test_version_works_without_a_command() -> None:
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.output.startswith("bcsac ")


def test_help_lists_the_commands_in_pipeline_order() -> None:
    text = runner.invoke(app, ["--help"]).output
    panel = text[text.index("Commands") :].splitlines()
    lines = [line[2:].split(" ")[0] for line in panel if line.startswith("│ ") and line[2] != " "]
    listed = [name for name in lines if name in PIPELINE_ORDER]
    assert listed == list(PIPELINE_ORDER)
