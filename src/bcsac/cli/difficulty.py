"""Difficulty commands: the ``difficulty`` group (label, import-labels, features, train, score)
and ``bucket``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from bcsac import config
from bcsac.cli import tables
from bcsac.cli.app import app
from bcsac.cli.common import (
    JsonOpt,
    SetOpt,
    config_flag,
    config_option,
    console,
    fail,
    fields_epilog,
    print_json_or,
    run_with_progress,
)
from bcsac.difficulty.config import DifficultyConfig

difficulty_app = typer.Typer(
    help=(
        "Difficulty labels and model: label by re-simulation (or import labels), train the "
        "classifier on the logged scenes, score any dataset.\n\n"
        "Order:  bcsac difficulty label ds/  ->  train ds/  ->  score ds/  ->  bcsac bucket ds/"
        "  (train and score compute and cache the features: difficulty features ds/)"
    ),
    no_args_is_help=True,
)
app.add_typer(difficulty_app, name="difficulty")
DifficultyConfigOpt = Annotated[Path | None, config_option("difficulty")]
DifficultyWorkersOpt = Annotated[
    int, typer.Option("--workers", min=1, help="Processes computing the features (per shard).")
]


def _difficulty_config(
    cfg_file: Path | None, overrides: list[str] | None, flags: dict[str, Any] | None = None
) -> Any:
    return config.resolve(DifficultyConfig, cfg_file, "difficulty", overrides, flags)


@difficulty_app.command("label", epilog=fields_epilog(DifficultyConfig))
def difficulty_label(
    ds: Annotated[Path, typer.Argument(help="A dataset folder (ingested; actions not needed).")],
    planner: Annotated[
        str | None,
        config_flag(
            DifficultyConfig, "planner", "--planner", "Reference planner: idm or const-vel."
        ),
    ] = None,
    cfg_file: DifficultyConfigOpt = None,
    overrides: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Re-simulate every segment with the reference planner; a collision or near miss is hard.

    Writes table difficulty_labels (label, source, collision, near_miss) for both splits.

    Example:  bcsac difficulty label ds/ --planner idm --set label_near_miss_m=0.5
    """
    from bcsac.difficulty.pipeline import label

    cfg = _difficulty_config(cfg_file, overrides, {"planner": planner})
    report = run_with_progress("label", lambda on_progress: label(ds, cfg, on_progress=on_progress))
    print_json_or(as_json, report, lambda: tables.print_label_report(report, ds))


@difficulty_app.command("import-labels")
def difficulty_import_labels(
    ds: Annotated[Path, typer.Argument(help="A dataset folder.")],
    labels: Annotated[
        Path, typer.Argument(help="Parquet or CSV with columns segment_id and label (0/1).")
    ],
    cfg_file: DifficultyConfigOpt = None,
    overrides: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Use your own labels: they win over planner labels where both exist.

    Example:  bcsac difficulty import-labels ds/ my_labels.parquet
    """
    from bcsac.difficulty.pipeline import label

    if not labels.is_file():
        raise fail(f"{labels} does not exist")
    cfg = _difficulty_config(cfg_file, overrides)
    report = run_with_progress(
        "label",
        lambda on_progress: label(ds, cfg, on_progress=on_progress, import_path=labels),
    )
    print_json_or(as_json, report, lambda: tables.print_label_report(report, ds))


@difficulty_app.command("train", epilog=fields_epilog(DifficultyConfig))
def difficulty_train(
    ds: Annotated[Path, typer.Argument(help="A labelled dataset (bcsac difficulty label).")],
    workers: DifficultyWorkersOpt = 1,
    cfg_file: DifficultyConfigOpt = None,
    overrides: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Train the classifier on the logged scenes of the train split (it never sees a rollout).

    Validation holds out whole vehicle-days; early stopping on the validation loss. Saves
    DS/models/difficulty.pt and reports ROC-AUC, PR-AUC, calibration error and the base rate.

    Example:  bcsac difficulty train ds/ --set seed=1
    """
    from bcsac.difficulty.pipeline import train

    cfg = _difficulty_config(cfg_file, overrides)
    report = run_with_progress(
        "train", lambda on_progress: train(ds, cfg, on_progress=on_progress, workers=workers)
    )
    print_json_or(as_json, report, lambda: tables.print_difficulty_model(report, ds))


@difficulty_app.command("features", epilog=fields_epilog(DifficultyConfig))
def difficulty_features(
    ds: Annotated[Path, typer.Argument(help="Any ingested dataset.")],
    workers: DifficultyWorkersOpt = 1,
    cfg_file: DifficultyConfigOpt = None,
    overrides: SetOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Compute the logged-scene features once and cache them (table difficulty_features).

    train and score run this step themselves when the cache is missing or stale; run it on its
    own to spread the work over processes. Scoring from the cache reads one small table.

    Example:  bcsac difficulty features ds/ --workers 2
    """
    from bcsac.difficulty.pipeline import features

    cfg = _difficulty_config(cfg_file, overrides)
    report = run_with_progress(
        "features", lambda on_progress: features(ds, cfg, on_progress=on_progress, workers=workers)
    )
    print_json_or(
        as_json,
        report,
        lambda: console.print(
            f"{'up to date: ' if report.get('up_to_date') else ''}features of "
            f"{report.get('rows')} segments -> {ds}/difficulty_features"
        ),
    )


@difficulty_app.command("score")
def difficulty_score(
    ds: Annotated[Path, typer.Argument(help="Any ingested dataset, seen by the model or not.")],
    model: Annotated[
        Path | None, typer.Option("--model", help="Model file (default DS/models/difficulty.pt).")
    ] = None,
    workers: DifficultyWorkersOpt = 1,
    as_json: JsonOpt = False,
) -> None:
    """Score every segment (predicted probability that it is hard): writes table difficulty.

    Reads the cached features (table difficulty_features), computing them first when missing.

    Example:  bcsac difficulty score new_ds/ --model ds/models/difficulty.pt
    """
    from bcsac.difficulty.pipeline import score

    report = run_with_progress(
        "score", lambda on_progress: score(ds, model, on_progress=on_progress, workers=workers)
    )
    print_json_or(
        as_json,
        report,
        lambda: console.print(
            f"{'up to date: ' if report.get('up_to_date') else ''}scored {report.get('rows')} "
            f"with model {report.get('model_id')} -> {ds}/difficulty"
        ),
    )


@app.command("bucket")
def bucket_cmd(
    ds: Annotated[Path, typer.Argument(help="A scored dataset (bcsac difficulty score).")],
    top: Annotated[
        list[float] | None,
        typer.Option("--top", help="Top-N %% bucket (repeatable); 1, 10 and 50 always come too."),
    ] = None,
    reference: Annotated[
        Path | None,
        typer.Option("--reference", help="Scored dataset whose scores set the percentiles."),
    ] = None,
    as_json: JsonOpt = False,
) -> None:
    """Cut Top1 / Top10 / Top50 (and any --top N) buckets by score percentile; writes buckets.

    Percentile thresholds come from the reference set (default: DS's own train split). Prints
    counts and label rates per bucket and split, and saves DS/plots/buckets.png.

    Example:  bcsac bucket ds/ --top 10   then   bcsac simulate ds/ --bucket top10
    """
    from bcsac.difficulty.pipeline import bucket

    tops = tuple(sorted({1.0, 10.0, 50.0, *(top or [])}))
    rows = bucket(ds, tops, reference)
    print_json_or(as_json, rows, lambda: tables.print_buckets(rows, ds))
