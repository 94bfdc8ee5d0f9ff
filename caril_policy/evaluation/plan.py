"""caril-eval's plan: what to evaluate and how, checked once, before any work starts, into a typed
:class:`EvalPlan` that every stage of :mod:`caril_policy.evaluation.pipeline` reads."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path

from caril_policy.cli_support import UsageError
from caril_policy.configuration_caril import CarilConfig
from caril_policy.evaluation.analysis.improved_choice import read_choice
from caril_policy.evaluation.checkpoints import train_dir_checkpoints, trained_world, training_dataset_root
from caril_policy.evaluation.closed_loop.arm_names import EXPERT, HANDOVER, IMPROVED, handover_base, handover_name
from caril_policy.evaluation.closed_loop.arms import ARMS, check_arms
from caril_policy.evaluation.closed_loop.conditions import check_conditions
from caril_policy.evaluation.closed_loop.experiment import Protocol
from caril_policy.evaluation.closed_loop.handover import RANDOM_SCORE
from caril_policy.evaluation.closed_loop.lerobot_arm import check_drivable, parse_policy_flags, policy_runs
from caril_policy.executor import Executor, connect, make_executor
from caril_policy.modeling_caril import check_checkpoint_weights
from caril_policy.sim.roads import TOWNS
from caril_policy.sim.world import World


@dataclass(frozen=True)
class EvalPlan:
    """Everything a caril-eval run needs, checked."""

    runs: dict[str, dict[str, str]]  # run name -> checkpoint label -> pretrained_model path
    baselines: dict[str, dict[str, str]]  # the regression-only runs, aligned with ``runs`` (or empty)
    protocol: Protocol  # the world, arms, conditions and their scenarios
    test_root: Path  # the prepared test split
    val_root: Path | None  # labelled in-distribution frames: temperatures and score thresholds
    offline_sets: dict[str, Path]  # name -> labelled shifted test set
    mc_passes: int
    handover_hold: int  # steps the expert drives at least
    device: str
    workers: int  # closed-loop processes
    executor: Executor  # where the closed-loop jobs run: the local pool or Ray
    output: Path
    policies: dict[str, dict[str, str]] = field(default_factory=dict)  # --policy NAME -> run -> pretrained_model
    improved: dict | None = None  # the improved correction's choice on the tune stream (--improved-correction)

    @property
    def labels(self) -> list[str]:
        """The checkpoint labels every run has, in order; the last is the final checkpoint."""
        return list(next(iter(self.runs.values())))


def split(text: str) -> list[str]:
    return [item.strip() for item in text.split(",") if item.strip()]


def resolve_runs(train_dirs: list[Path], checkpoint_paths: list[str], which: str) -> dict[str, dict[str, str]]:
    """Run name -> checkpoint label -> path, for every ``--train-dir`` and ``--checkpoint``; every run
    must have the same checkpoint labels (so checkpoints pool across runs)."""
    runs: dict[str, dict[str, str]] = {}

    def add(name: str, checkpoints: dict[str, str]) -> None:
        unique = name
        while unique in runs:
            unique += "_"
        runs[unique] = checkpoints

    for train_dir in train_dirs:
        add(train_dir.resolve().name, train_dir_checkpoints(train_dir, which))
    for path in checkpoint_paths:  # a missing one is named by CarilConfig.from_pretrained in build_plan()
        add(Path(path).parent.name if Path(path).name == "pretrained_model" else Path(path).name, {"final": path})
    if not runs:
        raise UsageError("give at least one --train-dir or --checkpoint")
    labels = {tuple(checkpoints) for checkpoints in runs.values()}
    if len(labels) > 1:
        raise UsageError(f"the runs have different checkpoints {sorted(labels)}; evaluate runs of the same length")
    return runs


def build_plan(
    *,
    train_dir: list[Path],
    checkpoint: list[str],
    checkpoints: str,
    test_dataset: Path | None,
    val_dataset: Path | None,
    offline_set: list[str],
    regression_only_dir: list[Path],
    mc_passes: int,
    policy: list[str],
    handover_scores: str,
    handover_rates: str,
    handover_hold: int,
    handover_conditions: str,
    arms: str,
    improved_correction: Path | None,
    conditions: str,
    scenarios: int,
    town: str,
    trials: int,
    seed: int,
    scenario_stream: str,
    n_points: int,
    device: str,
    workers: int,
    executor: str,
    ray_address: str | None,
    output: Path,
    overwrite: bool,
) -> EvalPlan:
    """The plan of caril-eval's arguments (keywords named as its flags), checked before any work starts;
    bad input raises a :class:`UsageError` naming the flag."""
    for name, value, low in (
        ("--trials", trials, 1),
        ("--scenarios", scenarios, 1),
        ("--n-points", n_points, 10),
        ("--workers", workers, 1),
        ("--seed", seed, 0),
    ):
        if value < low:
            raise UsageError(f"{name} must be at least {low}, got {value}")
    checked_executor = make_executor(executor, ray_address)
    if town not in TOWNS:
        raise UsageError(f"unknown town {town!r}; valid choices: {', '.join(TOWNS)}")
    try:
        checked_conditions = check_conditions(split(conditions))
        extra_arms = handover_arms(handover_scores, handover_rates)
        anchors = [arm for arm in curve_anchors(extra_arms) if arm not in split(arms)]
        policies = parse_policy_flags(policy, reserved=set(ARMS))
        checked_arms = check_arms(split(arms) + anchors + extra_arms + list(policies), policies=policies)
        checked_handover_conditions = tuple(c.name for c in check_conditions(split(handover_conditions)))
    except ValueError as error:
        raise UsageError(str(error)) from error
    if scenario_stream not in ("eval", "tune"):
        raise UsageError(f"--scenario-stream {scenario_stream}: choose eval or tune")
    fixed = [c.name for c in checked_conditions if c.suite == "paper"]
    if scenario_stream != "eval" and fixed:
        raise UsageError(
            f"--scenario-stream {scenario_stream}: {', '.join(fixed)} drive(s) the paper's fixed routes, which have "
            "the evaluation stream only; leave them out of --conditions"
        )
    if handover_hold < 1:
        raise UsageError(f"--handover-hold must be at least 1, got {handover_hold}")
    if extra_arms and set(checked_handover_conditions) - {c.name for c in checked_conditions}:
        raise UsageError(f"--handover-conditions {list(checked_handover_conditions)} must be among --conditions")
    if not checked_conditions or not checked_arms:
        raise UsageError("--conditions and --arms must name at least one each")
    if output.exists() and not overwrite:
        raise UsageError(f"{output} exists; pass --overwrite to replace it")
    if output.exists() and not (output / "results.json").is_file():
        raise UsageError(f"{output} is not a caril-eval output (no results.json); --overwrite only replaces those")
    runs = resolve_runs(train_dir, checkpoint, checkpoints)
    if mc_passes < 2:
        raise UsageError(f"--mc-passes must be at least 2, got {mc_passes}")
    baselines = _baseline_runs(regression_only_dir, checkpoints, runs)
    lerobot_runs = policy_runs(policies, list(runs))
    sets = _offline_sets(offline_set)
    improved = _improved_choice(improved_correction, runs, [arm.name for arm in checked_arms])
    for arm in checked_arms + ([ARMS[improved["chosen"]]] if improved else []):
        missing = {
            "validation": val_dataset is None,
            "ensemble": len(runs) < 2,
            "regression_only": not baselines,
            "improved": improved is None,
        }.get(arm.needs, False)
        if missing:
            raise UsageError(
                f"the {arm.name} arm needs "
                + {
                    "validation": "--val-dataset",
                    "ensemble": "at least two training runs",
                    "regression_only": "--regression-only-dir",
                    "improved": "--improved-correction TUNE_RESULTS (a caril-eval --scenario-stream tune run's "
                    "results.json with the candidate rules among its arms)",
                }[arm.needs]
            )
    paths = [path for run_checkpoints in runs.values() for path in run_checkpoints.values()]
    configs = {path: CarilConfig.from_pretrained(path) for path in paths}
    for path in paths:
        check_checkpoint_weights(path)  # a damaged model.safetensors: one sentence naming it, before any work
    check_same_steering_scale(configs)
    worlds = {trained_world(config) for config in configs.values()}
    if len(worlds) > 1:
        raise UsageError(world_difference({path: trained_world(config) for path, config in configs.items()}))
    data_root = training_dataset_root(paths[-1])
    test_root = test_dataset or (data_root.parent / "test" if data_root is not None else None)
    if test_root is None or not (test_root / "meta" / "info.json").is_file():
        raise UsageError(f"no test split at {test_root}; pass --test-dataset <prepared>/test")
    world = worlds.pop()
    for name, paths in lerobot_runs.items():
        for path in paths.values():
            check_drivable(name, path, world)
    protocol = Protocol(
        world=world,
        arms=tuple(arm.name for arm in checked_arms),
        conditions=tuple(checked_conditions),
        scenarios=scenarios,
        seed=seed,
        paper_town=town,
        paper_trials=trials,
        n_points=n_points,
        stream=scenario_stream,
        arm_conditions={
            arm.name: checked_handover_conditions
            for arm in checked_arms
            if arm.name.startswith(HANDOVER + ":") or arm.name in anchors
        },
    )
    for name, root in {"--val-dataset": val_dataset, **sets}.items():
        if root is not None and not (root / "meta" / "info.json").is_file():
            raise UsageError(f"{name}: no LeRobot dataset at {root}")
    connect(checked_executor)
    return EvalPlan(
        runs=runs,
        baselines=baselines,
        protocol=protocol,
        test_root=test_root,
        val_root=val_dataset,
        offline_sets=sets,
        mc_passes=mc_passes,
        handover_hold=handover_hold,
        device=device,
        workers=workers,
        executor=checked_executor,
        output=output,
        policies=lerobot_runs,
        improved=improved,
    )


def _improved_choice(path: Path | None, runs: dict, arms: list[str]) -> dict | None:
    """The tune run's choice of the improved correction for the ``caril_improved`` arm (``None`` without it)."""
    if path is None:
        return None
    if IMPROVED not in arms:
        raise UsageError(f"--improved-correction is the choice the {IMPROVED} arm drives: add {IMPROVED} to --arms")
    try:
        return read_choice(path, runs)
    except ValueError as error:
        raise UsageError(str(error)) from error


def check_same_steering_scale(configs: dict) -> None:
    """Refuse checkpoints with different steering scales: the ensemble and the offline scores average the
    networks' outputs in model units, which only mean the same steering at the same scale."""
    scales = {path: config.steering_scale for path, config in configs.items()}
    if len(set(scales.values())) > 1:
        listed = ", ".join(f"{path}: {scale:g}" for path, scale in scales.items())
        raise UsageError(
            f"the checkpoints have different steering scales ({listed}); caril-eval averages their outputs in model "
            "units (the ensemble, the offline scores), so evaluate together only runs trained on datasets of one "
            "steering scale (--policy.steering_scale), or each run on its own"
        )


def world_difference(worlds: dict[str, World]) -> str:
    """One sentence naming the :class:`World` fields in which two of the checkpoints' worlds differ."""
    (first, a), (second, b) = next(
        pair for pair in itertools.combinations(worlds.items(), 2) if pair[0][1] != pair[1][1]
    )
    differences = "; ".join(
        f"{name} {getattr(a, name)!r} in {first} vs {getattr(b, name)!r} in {second}"
        for name in World.__dataclass_fields__
        if getattr(a, name) != getattr(b, name)
    )
    return f"the checkpoints were trained for different worlds: {differences}; evaluate together only runs of one world"


def handover_arms(scores_text: str, rates_text: str) -> list[str]:
    """The hand-over arms of ``--handover-scores`` x ``--handover-rates``, plus the random baseline."""
    scores = split(scores_text)
    if not scores:
        return []
    try:
        rates = [float(rate) for rate in split(rates_text)]
    except ValueError:
        raise UsageError(f"--handover-rates must be numbers, got {rates_text!r}") from None
    return [handover_name(score, rate) for score in [*scores, RANDOM_SCORE] for rate in rates]


def curve_anchors(handover: list[str]) -> list[str]:
    """The arms the hand-over curves end at: each score's policy alone (expert share 0) and the expert alone (1).
    Those missing from ``--arms`` are driven in the hand-over conditions only."""
    bases = [handover_base(arm.split(":")[1]) for arm in handover]
    return list(dict.fromkeys([*bases, EXPERT])) if handover else []


def _offline_sets(items: list[str]) -> dict[str, Path]:
    sets = {}
    for item in items:
        name, _, directory = item.partition("=")
        if not name or not directory or name in ("test", *sets):
            raise UsageError(f"--offline-set wants NAME=DIR with a new name other than 'test', got {item!r}")
        sets[name] = Path(directory)
    return sets


def _baseline_runs(directories: list[Path], which: str, runs: dict) -> dict[str, dict[str, str]]:
    """Run name -> checkpoint label -> path of the regression-only runs, aligned with ``runs``."""
    if not directories:
        return {}
    if len(directories) != len(runs):
        raise UsageError(f"give one --regression-only-dir per training run ({len(runs)}), got {len(directories)}")
    labels = list(next(iter(runs.values())))
    baselines = {}
    for run, directory in zip(runs, directories, strict=True):
        run_checkpoints = train_dir_checkpoints(directory, which)
        if list(run_checkpoints) != labels:
            raise UsageError(f"{directory} has checkpoints {list(run_checkpoints)}, the CARIL runs {labels}")
        baselines[run] = run_checkpoints
    return baselines
