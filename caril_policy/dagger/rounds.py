"""The rounds of a caril-dagger run: for each starting checkpoint (training run), one strategy after the
other, each stage resumable.

The setting: the policy is deployed on a target condition (``--target``: a shift-axis level such as
``curvature:3``, ``held_out``, or ``nominal`` for the training distribution itself) and asks for help there.
A round ``r`` of a strategy from a run's checkpoint: (1) drive the round's ``scenarios_per_round`` roads of
the target's ``adapt`` stream in the target's world (the same roads for every strategy and run) and (2)
label at most ``budget`` of the visited states with the expert (:mod:`caril_policy.dagger.strategies`),
each with its mirrored copy as caril-prepare makes them -> ``labels/``; (3) append them (``label_copies``
times: the round's weight in lerobot-train's uniform sampling) to the previous round's dataset ->
``dataset/``; (4) train on the whole aggregate with lerobot-train (:func:`training_plan`: ``from_scratch``
with the base run's recipe, or ``warm_start`` from the last checkpoint) -> ``train/``; (5) measure both heads
on the new labels before and after that training (:mod:`caril_policy.dagger.label_fit`) -> ``fit.json``; (6)
evaluate the new checkpoint on the target's evaluation scenarios (its ``eval`` stream, never driven by a
round) -> ``eval.json``.
Each stage's output appears (by rename) only when it is complete, so ``--resume`` reruns the first
missing stage and everything after it; a stage's inputs are the previous stages' files, so a resumed
run writes the same datasets as an uninterrupted one.

Layout of ``output``: ``settings.json``; ``base/`` (round 0: the training split with the provenance
columns, shared by every run); and per run ``<run>/initial_eval.json`` (its starting checkpoint, shared
by all strategies) and ``<run>/<strategy>/round_<r>/{labels,dataset,train,fit.json,eval.json}``. Every run drives
the same roads and is evaluated on the same scenarios, so outcomes pair by (run, scenario).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from lerobot.datasets import LeRobotDataset

from caril_policy.caril_metadata import write_text_atomic
from caril_policy.dagger.aggregated_dataset import append, read_round_record, write_base, write_labels
from caril_policy.dagger.label_fit import label_fit
from caril_policy.dagger.strategies import Strategy, expert_visits, parse_strategy, policy_visits
from caril_policy.evaluation.checkpoints import trained_world
from caril_policy.evaluation.closed_loop.arms import CarilArm, load_policy
from caril_policy.evaluation.closed_loop.conditions import NOMINAL, Condition, check_conditions
from caril_policy.evaluation.closed_loop.experiment import stream_seed
from caril_policy.evaluation.closed_loop.handover import HandoverArm, threshold_for_rate
from caril_policy.evaluation.closed_loop.rollout import run_trials
from caril_policy.evaluation.offline.uncertainty_quality import predict_frames
from caril_policy.executor import LOCAL, Executor, run_on_ray
from caril_policy.json_values import to_jsonable

STREAM = "adapt"  # the scenario stream of the rounds' roads (recording and evaluation have their own)
TRAINING = ("from_scratch", "warm_start")
EVAL_ARM = "caril"
TEST_INTERRUPT_ENV = "CARIL_DAGGER_TEST_INTERRUPT"  # "<strategy>:<round>:<stage>": SIGKILL after that stage


def weighting(copies: int) -> dict:
    """How lerobot-train draws a round's aggregate (``label_copies`` and ``sampler``, as every record states it):
    LeRobot's shuffled loader, uniform over its frames (0.6.1's ``EpisodeAwareSampler`` takes no weights), so
    ``copies`` of each round's labels weight them ``copies`` times."""
    how = "no weighting of rounds" if copies == 1 else f"each round's labels appended {copies} times"
    return {
        "label_copies": copies,
        "sampler": f"uniform over every frame of the aggregate (LeRobot's shuffled loader; {how})",
    }


@dataclass(frozen=True)
class Settings:
    """Everything that fixes a run's results (``settings.json``; ``--resume`` needs the same)."""

    runs: tuple[tuple[str, str], ...]  # (name, pretrained_model directory) of each starting checkpoint
    dataset: str  # the prepared training split it was trained on
    val_dataset: str | None  # validation frames: the hand-over thresholds
    strategies: tuple[str, ...]
    rounds: int
    budget: int  # expert labels per round
    label_copies: int  # how many times each round's labels (with their mirrored copies) join the aggregate
    scenarios_per_round: int
    target: str  # the condition deployed on: the rounds' roads and the evaluation
    training: str  # one of TRAINING
    steps: int | None  # training steps per round (None: the training mode's rule, see training_plan)
    warm_start_lr: float
    warm_start_epochs: float
    eval_scenarios: int
    handover_rate: float
    hold: int
    mc_passes: int
    max_steps: int | None
    seed: int

    def to_dict(self) -> dict:
        return to_jsonable(asdict(self))


def target_condition(name: str) -> Condition:
    """The condition ``--target`` names (a condition, or ``<axis>:<level>``); the paper's fixed routes have
    no adapt stream, so they are refused."""
    conditions = check_conditions([name])
    if len(conditions) != 1:
        raise ValueError(
            f"--target {name!r} names {len(conditions)} conditions (an axis); name one level, e.g. {name}:3"
        )
    if conditions[0].suite == "paper":
        raise ValueError(
            f"--target {name!r} drives the paper's fixed routes: it has no adapt stream to drive rounds on"
        )
    return conditions[0]


def setting(target: str) -> dict:
    """results.json's ``setting``: deployment on a new road distribution, or rounds on the training one."""
    condition = target_condition(target)
    return {
        "name": "training_distribution" if condition.name == NOMINAL else "deployment",
        "target": condition.name,
        "description": condition.description,
        "rounds_stream": STREAM,
        "evaluation_stream": "eval",
    }


def round_dir(output: Path, run: str, strategy: str, round_index: int) -> Path:
    return output / run / strategy.replace(":", "_") / f"round_{round_index}"


def checkpoint_of(output: Path, run: tuple[str, str], strategy: str, round_index: int) -> str:
    """The policy of ``run`` after ``round_index`` rounds of ``strategy`` (round 0: its starting checkpoint)."""
    if round_index == 0:
        return run[1]
    here = round_dir(output, run[0], strategy, round_index)
    return str(here / "train" / "checkpoints" / "last" / "pretrained_model")


def dataset_of(output: Path, run: str, strategy: str, round_index: int) -> Path:
    return output / "base" if round_index == 0 else round_dir(output, run, strategy, round_index) / "dataset"


def round_scenarios(settings: Settings, round_index: int):
    """Round ``round_index``'s roads: the next ``scenarios_per_round`` of the target's adapt stream."""
    first = (round_index - 1) * settings.scenarios_per_round
    drawn = target_condition(settings.target).scenarios(
        first + settings.scenarios_per_round, settings.seed, "", 0, STREAM
    )
    return drawn[first:]


def evaluation_scenarios(settings: Settings):
    """The target's evaluation scenarios: the first ``eval_scenarios`` of its eval stream (caril-eval's)."""
    return target_condition(settings.target).scenarios(settings.eval_scenarios, settings.seed, "", 0, "eval")


def _world(loaded, settings: Settings):
    """The target's world for a loaded policy: the world it was trained in with the target's changes."""
    trained = trained_world(loaded.policy.config).replace(max_steps=settings.max_steps)
    return target_condition(settings.target).world(trained)


def _interrupt(strategy: str, round_index: int, stage: str) -> None:
    """The test hook :data:`TEST_INTERRUPT_ENV` (in the first run that reaches that stage)."""
    if os.environ.get(TEST_INTERRUPT_ENV) == f"{strategy}:{round_index}:{stage}":
        os.kill(os.getpid(), signal.SIGKILL)


def _stream_seeds(scenarios, run_index: int) -> list[int]:
    """The CARIL arm's trial streams, as caril-eval draws them for training run ``run_index``."""

    return [stream_seed(s, EVAL_ARM, run_index) for s in scenarios]


def visit_and_choose(
    settings: Settings, strategy: Strategy, loaded, scenarios, noise: dict, round_index: int, run_index: int
):
    """Drive the round's roads as ``strategy`` says; the visited frames, the chosen ones and a summary. The
    expert's burden (ThriftyDAgger's) is the steps it drove up to the last labelled state plus the states it
    labelled (the round could have stopped at its last label)."""

    world = _world(loaded, settings)
    threshold = None
    if strategy.driver == "expert":
        visits = expert_visits(scenarios, world, noise)
    else:
        arm = CarilArm(loaded, correction=True, mc_passes=settings.mc_passes, monitor_mc=strategy.score == "mc_std")
        if strategy.driver == "handover":
            threshold = threshold_for_rate(_validation_scores(settings, loaded)[strategy.score], settings.handover_rate)
            arm = HandoverArm(arm, strategy.score, threshold, settings.hold)
        visits = policy_visits(arm, scenarios, world, _stream_seeds(scenarios, run_index), strategy.score)
    chosen = strategy.select(visits, settings.budget, (settings.seed, run_index, round_index))
    driving = np.array([v["expert_driving"] for v in visits], dtype=bool)
    expert_steps = int(driving[: chosen[-1] + 1].sum()) if chosen else 0
    record = {
        "round": round_index,
        "strategy": strategy.name,
        "score": strategy.score,
        "threshold": threshold,
        "scenarios": [s.key for s in scenarios],
        "visited": len(visits),
        "visited_expert_share": float(driving.mean()),
        "labels": len(chosen),
        "labels_expert_driving": int(driving[chosen].sum()),
        "expert_steps": expert_steps,
        "expert_burden": expert_steps + len(chosen),
    }
    return visits, chosen, record


def _validation_scores(settings: Settings, loaded) -> dict:

    root = Path(settings.val_dataset)
    return predict_frames(loaded, LeRobotDataset(repo_id=f"local/{root.name}", root=root), settings.mc_passes)


def base_recipe(run_checkpoint: str) -> dict:
    """The starting run's lerobot-train config (its checkpoint's ``train_config.json``)."""
    return json.loads((Path(run_checkpoint) / "train_config.json").read_text())


def _learning_rate(recipe: dict) -> float:
    """The learning rate lerobot-train uses with ``recipe``: the policy's preset or the optimizer's."""
    return recipe["policy"]["optimizer_lr"] if recipe["use_policy_training_preset"] else recipe["optimizer"]["lr"]


def training_plan(settings: Settings, recipe: dict, frames: int) -> dict:
    """How a round trains on an aggregate of ``frames`` frames, from the base run's ``recipe``.

    * ``from_scratch``: a fresh network with the base run's recipe (its steps, or ``steps``; at least one
      pass over the aggregate: ``steps x batch >= frames``), learning rate and seed (so rounds differ by
      their data only).
    * ``warm_start``: the last checkpoint, a fresh optimizer at ``warm_start_lr``, ``warm_start_epochs``
      passes over the aggregate (steps in proportion to the data; or ``steps``)."""
    batch = recipe["batch_size"]
    if settings.training == "from_scratch":
        steps = max(settings.steps or recipe["steps"], math.ceil(frames / batch))
        lr, init = _learning_rate(recipe), "fresh"
    else:
        steps = settings.steps or math.ceil(settings.warm_start_epochs * frames / batch)
        lr, init = settings.warm_start_lr, "last checkpoint"
    return {"mode": settings.training, "init": init, "steps": steps, "batch_size": batch, "lr": lr, "frames": frames}


def train_round(plan: dict, previous: str, base: str, dataset: Path, output: Path, repo_id: str, seed: int) -> None:
    """Train on ``dataset`` with lerobot-train as ``plan`` (:func:`training_plan`) says: from the base run's
    ``train_config.json`` (``base``: its checkpoint), fresh, or from ``previous`` (``--policy.path``); its
    output goes to ``<output>.log``."""
    staging = output.with_name(output.name + ".writing")
    shutil.rmtree(staging, ignore_errors=True)
    recipe = base_recipe(base)
    lr_flag = "--policy.optimizer_lr" if recipe["use_policy_training_preset"] else "--optimizer.lr"
    start = [f"--policy.path={previous}"] if plan["init"] == "last checkpoint" else []
    command = [
        str(Path(sys.executable).parent / "lerobot-train"),
        f"--config_path={Path(base) / 'train_config.json'}",
        *start,
        f"--dataset.root={dataset.resolve()}",
        f"--dataset.repo_id={repo_id}",
        f"--output_dir={staging}",
        f"--steps={plan['steps']}",
        f"--save_freq={plan['steps']}",
        f"--batch_size={plan['batch_size']}",
        f"{lr_flag}={plan['lr']}",
        f"--seed={seed}",
    ]
    log = output.with_name(output.name + ".log")
    with log.open("w") as stream:
        code = subprocess.run(command, stdout=stream, stderr=subprocess.STDOUT).returncode
    if code != 0:
        tail = "".join(log.read_text().splitlines(keepends=True)[-15:])
        raise RuntimeError(
            f"lerobot-train failed (exit code {code}) training {output} (log {log}):\n{tail}\nfix the cause and "
            "rerun with --resume (finished stages are kept)"
        )
    os.rename(staging, output)


def evaluate(settings: Settings, checkpoint: str, run_index: int) -> dict:
    """Departures of the CARIL arm on the target's evaluation scenarios (the same for every checkpoint)."""

    loaded = load_policy(checkpoint)
    scenarios = evaluation_scenarios(settings)
    trials = run_trials(
        CarilArm(loaded, correction=True), scenarios, _world(loaded, settings), _stream_seeds(scenarios, run_index)
    )
    departed = [bool(t.off_road) for t in trials]
    return {
        "checkpoint": checkpoint,
        "condition": settings.target,
        "scenarios": [t.scenario.key for t in trials],
        "departed": departed,
        "departures": sum(departed),
        "n": len(departed),
        "departure_rate": sum(departed) / len(departed),
    }


def _write_json(path: Path, value: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(to_jsonable(value), indent=2))


def run_rounds(settings: Settings, output: Path, noise: dict, log=print, executor: Executor = LOCAL) -> None:
    """Every missing stage of every run's and strategy's rounds (see the module docs); on Ray, each run's
    starting evaluation and each (run, strategy) chain of rounds is one task (a chain stays in order)."""
    if not (output / "base").exists():
        log("round 0: the training split with provenance columns ...")
        write_base(Path(settings.dataset), output / "base", "local/dagger_base")
    chains = [
        (run_index, strategy)
        for run_index in range(len(settings.runs))
        for strategy in (None, *settings.strategies)  # None: the starting checkpoint's evaluation
    ]
    if executor.on_ray:
        initargs = (settings, output.resolve(), noise)  # a path any worker can use
        run_on_ray(_run_chain, chains, _init_chains, initargs, executor, lambda *_: None, _chain_name(settings))
        return
    _init_chains(settings, output, noise, log)
    for chain in chains:
        _run_chain(chain)


_CHAINS: dict = {}  # what a process runs chains with: settings, output, noise, log


def _init_chains(settings: Settings, output: Path, noise: dict, log=print) -> None:
    _CHAINS.update(settings=settings, output=output, noise=noise, log=log)


def _chain_name(settings: Settings):
    def name(chain: tuple[int, str | None]) -> str:
        run_index, strategy = chain
        run = settings.runs[run_index][0]
        return f"{run}'s starting evaluation" if strategy is None else f"the {strategy} rounds of {run}"

    return name


def _run_chain(chain: tuple[int, str | None]) -> None:
    """A run's starting evaluation (``strategy`` None) or all rounds of one strategy from a run, in order."""
    run_index, strategy = chain
    settings, output, noise, log = (_CHAINS[key] for key in ("settings", "output", "noise", "log"))
    run = settings.runs[run_index]
    if strategy is None:
        if not (output / run[0] / "initial_eval.json").exists():
            log(f"{run[0]}: evaluating the starting checkpoint on {settings.eval_scenarios} scenarios ...")
            _write_json(output / run[0] / "initial_eval.json", evaluate(settings, run[1], run_index))
        return
    for r in range(1, settings.rounds + 1):
        _run_round(settings, output, noise, (run_index, run), strategy, r, log)


def _run_round(settings: Settings, output: Path, noise: dict, indexed_run, name: str, r: int, log) -> None:
    """The missing stages of round ``r`` of strategy ``name`` from a run's checkpoint."""

    run_index, run = indexed_run
    here = round_dir(output, run[0], name, r)
    here.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    what = f"{run[0]} {name} round {r}"
    repo_id = f"local/dagger_{run[0]}_{name.replace(':', '_')}_round_{r}"
    if not (here / "labels").exists():
        scenarios = round_scenarios(settings, r)
        loaded = load_policy(checkpoint_of(output, run, name, r - 1))
        strategy = parse_strategy(name)
        visits, chosen, record = visit_and_choose(settings, strategy, loaded, scenarios, noise, r, run_index)
        write_labels(here / "labels", f"{repo_id}_labels", output / "base", visits, chosen, scenarios, record)
        log(
            f"{what}: visited {record['visited']} states on {len(scenarios)} roads "
            f"(expert driving {record['visited_expert_share']:.0%}), labelled {record['labels']}"
        )
        _interrupt(name, r, "labels")
    if not (here / "dataset").exists():
        record = read_round_record(here / "labels")
        previous = dataset_of(output, run[0], name, r - 1)
        append(previous, here / "labels", here / "dataset", repo_id, record | weighting(settings.label_copies))
        _interrupt(name, r, "dataset")
    if not (here / "train").exists():
        frames = json.loads((here / "dataset" / "meta" / "info.json").read_text())["total_frames"]
        plan = training_plan(settings, base_recipe(run[1]), frames)
        log(f"{what}: lerobot-train {settings.training}, {plan['steps']} steps on {frames} frames ...")
        warm = settings.seed + 1000 * run_index + r
        seed = base_recipe(run[1])["seed"] if settings.training == "from_scratch" else warm
        _write_json(
            here / "training.json", plan | {"seed": seed, "sampler": weighting(settings.label_copies)["sampler"]}
        )
        train_round(
            plan, checkpoint_of(output, run, name, r - 1), run[1], here / "dataset", here / "train", repo_id, seed
        )
        _interrupt(name, r, "train")
    if not (here / "fit.json").exists():
        before, after = checkpoint_of(output, run, name, r - 1), checkpoint_of(output, run, name, r)
        fit = label_fit(before, after, here / "labels", here / "dataset", settings.label_copies)
        _write_json(here / "fit.json", {"label_fit": fit})
    if not (here / "eval.json").exists():
        result = evaluate(settings, checkpoint_of(output, run, name, r), run_index)
        _write_json(here / "eval.json", result)
        log(f"{what}: {result['departures']}/{result['n']} departures ({time.perf_counter() - started:.0f} s)")
