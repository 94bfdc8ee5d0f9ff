"""What ``caril-dagger`` runs once its arguments are parsed (:mod:`caril_policy.dagger.cli`): the settings
checked before any work starts, then the rounds (:mod:`caril_policy.dagger.rounds`) and the comparison
(:mod:`caril_policy.dagger.comparison`) written as results.json, report.md and the figure."""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

from caril_policy.caril_metadata import read_caril_metadata, write_text_atomic
from caril_policy.cli_support import StoppedError, UsageError
from caril_policy.configuration_caril import CarilConfig
from caril_policy.dagger.comparison import collect_results, findings, plot_curves, report
from caril_policy.dagger.rounds import TRAINING, Settings, run_rounds, target_condition
from caril_policy.dagger.strategies import parse_strategy
from caril_policy.evaluation.checkpoints import training_dataset_root
from caril_policy.executor import Executor, connect, make_executor
from caril_policy.json_values import to_jsonable


def _run(path: Path) -> tuple[str, Path]:
    """(run name, pretrained_model directory) of a ``--checkpoint``: a lerobot-train output_dir is named by
    its directory, a pretrained_model directory by its own name or, inside an output_dir, by that one's."""
    if (path / "checkpoints" / "last" / "pretrained_model").is_dir():
        return path.resolve().name, path / "checkpoints" / "last" / "pretrained_model"
    if not (path / "config.json").is_file():
        raise UsageError(f"--checkpoint {path}: neither a pretrained_model directory nor a lerobot-train output_dir")
    if not (path / "train_config.json").is_file():
        raise UsageError(f"--checkpoint {path} has no train_config.json (lerobot-train writes one per checkpoint)")
    resolved = path.resolve()
    inside = resolved.name == "pretrained_model" and resolved.parent.parent.name == "checkpoints"
    return (resolved.parents[2].name if inside else resolved.name), path


def _runs(paths: list[Path]) -> list[tuple[str, Path]]:
    runs = [_run(path) for path in paths]
    names = [name for name, _ in runs]
    if len(set(names)) != len(names):
        raise UsageError(f"two --checkpoint runs have the same name ({', '.join(names)}); give distinct directories")
    return runs


def collection_noise(meta: dict, dataset: Path) -> dict:
    """The DART noise the dataset (its ``meta/caril.json``: ``meta``) was recorded with; ``bc`` drives with it."""
    collection = meta.get("source", {}).get("collection") or meta.get("collection")
    if not collection or "noise" not in collection:
        raise UsageError(f"--dataset {dataset}: its meta/caril.json records no caril-collect noise settings")
    return collection["noise"]


def build_settings(
    *,
    checkpoint: list[Path],
    dataset: Path | None,
    val_dataset: Path | None,
    output: Path,
    overwrite: bool,
    resume: bool,
    strategies: str,
    rounds: int,
    labels_per_round: int,
    label_copies: int,
    scenarios_per_round: int,
    steps_per_round: int | None,
    target: str,
    training: str,
    warm_start_lr: float,
    warm_start_epochs: float,
    eval_scenarios: int,
    handover_rate: float,
    handover_hold: int,
    mc_passes: int,
    max_steps: int | None,
    seed: int,
    executor: str,
    ray_address: str | None,
) -> tuple[Settings, dict, Executor]:
    """The run's settings, the DART noise of its dataset and where its chains run, from caril-dagger's
    arguments (keywords named as its flags), checked before any work starts; bad input raises a
    :class:`UsageError` naming the flag."""
    checked_executor = make_executor(executor, ray_address)
    runs = _runs(checkpoint)
    try:
        strategies = tuple(dict.fromkeys(s.strip() for s in strategies.split(",") if s.strip()))
        parsed = [parse_strategy(s) for s in strategies]
    except ValueError as error:
        raise UsageError(str(error)) from None
    if not strategies:
        raise UsageError("--strategies names none")
    for flag, value in (
        ("--rounds", rounds),
        ("--labels-per-round", labels_per_round),
        ("--label-copies", label_copies),
        ("--scenarios-per-round", scenarios_per_round),
        ("--steps-per-round", 1 if steps_per_round is None else steps_per_round),
        ("--eval-scenarios", eval_scenarios),
        ("--handover-hold", handover_hold),
        ("--max-steps", 1 if max_steps is None else max_steps),
    ):
        if value < 1:
            raise UsageError(f"{flag} must be at least 1, got {value}")
    if mc_passes < 2:
        raise UsageError(f"--mc-passes must be at least 2, got {mc_passes}")
    if not 0.0 < handover_rate < 1.0:
        raise UsageError(f"--handover-rate must be in (0, 1), got {handover_rate}")
    try:
        target_condition(target)
    except ValueError as error:
        raise UsageError(str(error)) from None
    if training not in TRAINING:
        raise UsageError(f"unknown --training {training!r}; valid: {', '.join(TRAINING)}")
    if not 0.0 < warm_start_lr < 1.0:
        raise UsageError(f"--warm-start-lr must be in (0, 1), got {warm_start_lr}")
    if warm_start_epochs <= 0:
        raise UsageError(f"--warm-start-epochs must be positive, got {warm_start_epochs}")
    if any(s.driver == "handover" for s in parsed) and val_dataset is None:
        raise UsageError("the hg_dagger strategies need --val-dataset (their hand-over threshold)")
    dataset = dataset or training_dataset_root(str(runs[0][1]))
    if dataset is None:
        raise UsageError(f"{runs[0][1]}'s train_config.json names no dataset.root; pass --dataset")
    for flag, root in (("--dataset", dataset), ("--val-dataset", val_dataset)):
        if root is not None and not (root / "meta" / "info.json").is_file():
            raise UsageError(f"{flag}: no LeRobot dataset at {root}")
    try:
        meta = read_caril_metadata(dataset)
    except FileNotFoundError as error:
        raise UsageError(f"--dataset: {error}") from None
    for _, checkpoint in runs:
        trained_at = CarilConfig.from_pretrained(checkpoint).steering_range_rad
        if meta["steering_range_rad"] != trained_at:
            raise UsageError(
                f"--dataset {dataset} (steering range {meta['steering_range_rad']} rad) is not the data of "
                f"{checkpoint} (trained at {trained_at} rad)"
            )
    settings = Settings(
        runs=tuple((name, str(checkpoint.resolve())) for name, checkpoint in runs),
        dataset=str(dataset.resolve()),
        val_dataset=str(val_dataset.resolve()) if val_dataset else None,
        strategies=strategies,
        rounds=rounds,
        budget=labels_per_round,
        label_copies=label_copies,
        scenarios_per_round=scenarios_per_round,
        target=target,
        training=training,
        steps=steps_per_round,
        warm_start_lr=warm_start_lr,
        warm_start_epochs=warm_start_epochs,
        eval_scenarios=eval_scenarios,
        handover_rate=handover_rate,
        hold=handover_hold,
        mc_passes=mc_passes,
        max_steps=max_steps,
        seed=seed,
    )
    _check_output(output, resume, overwrite, settings)
    noise = collection_noise(meta, dataset)
    connect(checked_executor)
    return settings, noise, checked_executor


def _check_output(output: Path, resume: bool, overwrite: bool, settings: Settings) -> None:
    saved = output / "settings.json"
    if resume and overwrite:
        raise UsageError("--resume and --overwrite exclude each other")
    if resume:
        if not saved.is_file():
            raise UsageError(f"--resume: no caril-dagger run at {output}")
        previous = json.loads(saved.read_text())
        current = settings.to_dict()
        differences = [f"{k}: {previous.get(k)!r} -> {v!r}" for k, v in current.items() if previous.get(k) != v]
        if differences:
            raise UsageError(
                f"--resume: {output} was run with other settings ({'; '.join(differences)}); repeat them, "
                "or pass --overwrite to start over"
            )
    elif output.exists() and any(output.iterdir()):
        if not overwrite:
            raise UsageError(f"--output {output} exists; pass --resume to continue it or --overwrite to replace it")
        if not saved.is_file():
            raise UsageError(f"--output {output} is not a caril-dagger output (no settings.json); not replacing it")


def _timing(output: Path, resumed: bool, started: float) -> dict:
    """Wall seconds of the run over all its invocations (a resumed run adds to the previous results')."""
    previous = output / "results.json"
    timing = {"seconds": 0.0, "invocations": 0}
    if resumed and previous.is_file():
        timing = json.loads(previous.read_text())["timing"]
    return {
        "seconds": round(timing["seconds"] + time.perf_counter() - started, 1),
        "invocations": timing["invocations"] + 1,
    }


def run_dagger(settings: Settings, noise: dict, output: Path, overwrite: bool, resume: bool, executor: Executor) -> int:
    """Every missing stage of the rounds, then results.json, the figure and report.md under ``output``."""
    if overwrite and output.exists():
        shutil.rmtree(output)
    output.mkdir(parents=True, exist_ok=True)
    write_text_atomic(output / "settings.json", json.dumps(settings.to_dict(), indent=2))
    started = time.perf_counter()
    try:
        run_rounds(settings, output, noise, executor=executor)
    except KeyboardInterrupt:
        print(f"\ninterrupted: finished stages stay in {output}; rerun the same command with --resume", file=sys.stderr)
        return 130
    except StoppedError as error:  # a lost Ray worker: one sentence (cli_support.run_command)
        raise StoppedError(
            f"{error}; the finished stages stay in {output}: rerun the same command with --resume to finish"
        ) from error
    results = collect_results(settings, output) | {"timing": _timing(output, resume, started)}
    write_text_atomic(output / "results.json", json.dumps(to_jsonable(results), indent=2))
    plot_curves(results, output)
    write_text_atomic(output / "report.md", report(results))
    print("\n".join(findings(results)))
    print(f"report:  {output / 'report.md'}\nresults: {output / 'results.json'}")
    return 0
