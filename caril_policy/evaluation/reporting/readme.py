"""Generate the README's headline results and the results pages under docs/results/, never typing a number.

    python -m caril_policy.evaluation.reporting.readme --run demo=outputs/demo [--run experiment=outputs/experiment]
    python -m caril_policy.evaluation.reporting.readme            # again from the committed records only

``--run NAME=DIR`` (a ``make demo`` / ``make experiment`` directory) first copies what the run wrote into
the committed record ``docs/results/NAME/`` (``eval/results.json``, ``timing.json``, the figures) and,
where ``make dagger`` ran, ``dagger/results.json`` with its figure into the record named after its make
target (``dagger`` for the demo, ``NAME-dagger`` otherwise). Everything is then written from the records:
a page ``docs/results/RECORD.md`` per record (full tables, every figure), the README's block between
``<!-- results:headline:begin -->`` and ``<!-- results:headline:end -->`` from the demo's record, its
``results:experiment`` block from the experiment's and its ``results:dagger`` block from the data aggregation
records. A page
without a record is left as it is; ``tests/test_readme.py`` checks that the committed README and pages
equal what the records give.
"""

import argparse
import json
import shutil
import sys
from pathlib import Path

from caril_policy.dagger.comparison import BURDEN_FIGURE as DAGGER_BURDEN_FIGURE
from caril_policy.dagger.comparison import FIGURE as DAGGER_FIGURE
from caril_policy.dagger.comparison import findings as dagger_findings
from caril_policy.dagger.comparison import last_round_table, verdicts
from caril_policy.dagger.comparison import table as dagger_table
from caril_policy.dagger.label_fit import fit_section
from caril_policy.evaluation.analysis.statistics import CORRECTIONS, FAMILIES, PRIMARY_PAIRS
from caril_policy.evaluation.closed_loop.arm_names import EXPERT, ORACLE, driving_arms
from caril_policy.evaluation.reporting.axes_section import axes_section, axes_summary_table
from caril_policy.evaluation.reporting.explain_section import explain_section
from caril_policy.evaluation.reporting.improved_section import improved_lines
from caril_policy.evaluation.reporting.report import (
    calibration_table,
    departures_table,
    handover_findings,
    handover_table,
    paired_table,
    primary_findings,
    runs_table,
    spread_line,
    summary,
    uncertainty_findings,
)

RESULTS = Path("docs") / "results"
HEADLINE = "headline"  # the README block
HEADLINE_RUN = "demo"  # the run whose record the README's headline shows
EXPERIMENT_RUN = "experiment"  # the run whose record the README's experiment block shows
DAGGER = "dagger"  # the README block of the data aggregation records (make dagger, make experiment-dagger)
HEADLINE_FIGURES = ("departures.png", "axis_*.png")  # patterns in the record


def _marker(name: str, end: str) -> str:
    return f"<!-- results:{name}:{end} -->"


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f} min"


def _timing(timing: dict | None) -> str:
    if not timing:
        return ""
    stages = ", ".join(
        f"{stage} {_minutes(timing[stage])}"
        for stage in ("collect", "prepare", "train", "tune", "evaluate")
        if stage in timing
    )
    if timing.get("train_act"):
        stages += f"; of the training, LeRobot's ACT {_minutes(timing['train_act'])}"
    install = (
        f", after its install step of {_minutes(timing['install'])} (seconds when `.venv` is already built)"
        if timing.get("install")
        else ""
    )
    return f"Wall time on this machine (2 cores): **{_minutes(timing['total'])}** ({stages}){install}."


def _load(record: Path, name: str) -> dict | None:
    path = record / name
    return json.loads(path.read_text()) if path.is_file() else None


def dagger_record(name: str) -> str:
    """The record (and make target) of a run's data aggregation: ``dagger`` for the demo."""
    return "dagger" if name == HEADLINE_RUN else f"{name}-dagger"


def _store(files: list[Path], record: Path) -> None:
    shutil.rmtree(record, ignore_errors=True)
    record.mkdir(parents=True)
    for path in files:
        shutil.copyfile(path, record / path.name)


def store_records(name: str, run_dir: Path, results: Path) -> None:
    """Copy a run's results, timing and figures (and its data aggregation's) into the committed records."""
    timing = [run_dir / "timing.json"] if (run_dir / "timing.json").is_file() else []
    figures = sorted((run_dir / "eval" / "figures").glob("*.png"))
    _store([run_dir / "eval" / "results.json", *timing, *figures], results / name)
    if (run_dir / "dagger" / "results.json").is_file():
        files = ("results.json", DAGGER_FIGURE, DAGGER_BURDEN_FIGURE)
        _store([run_dir / "dagger" / file for file in files], results / dagger_record(name))


def _page(record: Path, readme_dir: Path) -> str:
    """The link from the README to a record's results page."""
    return (record.parent / f"{record.name}.md").relative_to(readme_dir).as_posix()


def _setup_line(name: str, results: dict, timing: dict | None) -> str:
    setup = results["setup"]
    return (
        f"Generated by `make readme` from the `{name}` run ({setup['n_training_runs']} training runs, checkpoint "
        f"`{setup['final_checkpoint']}`, {setup['scenarios_per_condition']} scenarios per condition). "
        f"{_timing(timing)}"
    )


def key_arms(results: dict) -> list[str]:
    """The arms of the primary comparisons that ran, in their order, and the expert (the ceiling)."""
    named = dict.fromkeys([*(arm for pair in PRIMARY_PAIRS for arm in pair), EXPERT])
    return [arm for arm in named if arm in results["arms"]]


def _axes_lines(results: dict, arms: list[str]) -> list[str]:
    axes = results.get("axes")
    if not axes:
        return []
    intro = "Mean departure rate over each shift axis' levels (95% interval over runs, then scenarios):"
    return [intro, "", *axes_summary_table(axes, arms), ""]


def headline(record: Path, readme_dir: Path) -> str:
    """The README's results: the key arms' departure rates per condition, the summary, one figure, links."""
    results, timing = _load(record, "results.json"), _load(record, "timing.json")
    arms, conditions = key_arms(results), results["conditions"]
    page = _page(record, readme_dir)
    lines = [
        _setup_line(record.name, results, timing),
        "",
        "Departures (count, rate and 95% Wilson interval over runs x scenarios) of the arms the primary "
        "comparisons name:",
        "",
        *departures_table(conditions, arms),
        "",
        *_axes_lines(results, arms),
        "Arms: "
        + "; ".join(f"**{arm}**: {results['arms'][arm]}" for arm in arms)
        + ". Conditions: "
        + "; ".join(f"**{name}**: {text}" for name, text in results["setup"]["conditions"].items())
        + ".",
        "",
        *summary(results),
        "",
        *(
            f"![{f.stem}]({f.relative_to(readme_dir).as_posix()})"
            for pattern in HEADLINE_FIGURES
            for f in sorted(record.glob(pattern))
        ),
        "",
        f"Every arm, pair, run and figure: [{page}]({page}).",
    ]
    return "\n".join(lines)


def experiment_block(record: Path, readme_dir: Path) -> str:
    """The README's experiment block: its setup and wall time, each axis' mean departure rate of the key arms
    and the oracle gate, the primary comparisons and the improved correction's verdict, the link to its page."""
    results, timing = _load(record, "results.json"), _load(record, "timing.json")
    arms = key_arms(results) + ([ORACLE] if ORACLE in results["arms"] else [])
    page = _page(record, readme_dir)
    lines = [
        _setup_line(record.name, results, timing),
        "",
        *_axes_lines(results, arms),
        *primary_findings(results),
        *improved_lines(results),
        "",
        f"Every condition, arm, pair and figure: [{page}]({page}).",
    ]
    return "\n".join(lines)


def dagger_block(records: list[Path], readme_dir: Path) -> str:
    """The README's data aggregation block: per record (make dagger, make experiment-dagger) its wall time, the
    answers in words (dagger against bc, which strategy wins) and each strategy after its last round."""
    lines = []
    for record in records:
        results = _load(record, "results.json")
        page = _page(record, readme_dir)
        lines += [
            f"**`make {record.name}`** ({results['n_training_runs']} training runs, "
            f"{results['settings']['rounds']} rounds of at most {results['settings']['budget']} expert labels, "
            f"{results['training']['mode']}, target `{results['setting']['target']}`; "
            f"{_minutes(results['timing']['seconds'])} on this machine{_invocations(results['timing'])}; every "
            "round, pair and figure: "
            f"[{page}]({page})):",
            "",
            *(f"- {line}" for line in verdicts(results)),
            "",
            *last_round_table(results),
            "",
        ]
    return "\n".join(lines).rstrip("\n")


def _invocations(timing: dict) -> str:
    """How many caril-dagger invocations that wall time sums (a resumed run's: more than one)."""
    count = timing["invocations"]
    return "" if count == 1 else f" over {count} invocations (resumed)"


def results_page(record: Path) -> str:
    """``docs/results/NAME.md``: the run's full tables and every figure of its record."""
    results, timing = _load(record, "results.json"), _load(record, "timing.json")
    setup, conditions = results["setup"], results["conditions"]
    driving = driving_arms(results["arms"])
    figure = lambda name: f"![{name.removesuffix('.png')}]({record.name}/{name})"  # noqa: E731
    lines = [
        f"# Results: `make {record.name}`",
        "",
        _setup_line(record.name, results, timing),
        "",
        *summary(results),
        "",
        "Arms: " + "; ".join(f"**{n}**: {d}" for n, d in results["arms"].items()) + ".",
        "",
        "Conditions: " + "; ".join(f"**{n}**: {d}" for n, d in setup["conditions"].items()) + ".",
        "",
        "## Departures",
        "",
        "Count, rate and 95% Wilson interval over runs x scenarios:",
        "",
        *departures_table(conditions, driving),
        "",
        figure("departures.png"),
        "",
        *axes_section(results, {p.stem: f"{record.name}/{p.name}" for p in record.glob("axis_*.png")}, driving),
        *explain_section(results, {p.stem: f"{record.name}/{p.name}" for p in record.glob("explain.png")}),
        "## Paired comparisons",
        "",
        "Same (run, scenario) pairs; exact McNemar p pooled over runs (descriptive), the run-aware p (t-test over "
        "training runs of the per-run difference) adjusted within its family (primary: "
        f"{CORRECTIONS[FAMILIES['primary']]}, secondary: {CORRECTIONS[FAMILIES['secondary']]}); differences a − b "
        "with two-level bootstrap intervals (runs, then scenarios).",
        "",
        *paired_table(conditions),
        "",
        "## Per training run",
        "",
        *runs_table(conditions, driving),
        "",
        "## Is the confidence any good?",
        "",
        spread_line(results["classification_spread"]),
        "",
        "Error detection (AUROC of flagging a regression error above one bin, interval over runs) and calibration "
        "before / after temperature scaling:",
        "",
        *uncertainty_findings(results["uncertainty"]),
        "",
        *calibration_table(results["calibration"]),
        "",
    ]
    condition = setup.get("handover_condition")
    if condition:
        lines += [
            f"## Hand-over to the expert in `{condition}`",
            "",
            *handover_findings(condition, results["handover"], conditions[condition]["paired"]),
            "",
            *handover_table(results["handover"]),
            "",
            *paired_table({condition: conditions[condition]}, handover=True),
            "",
        ]
    if len(setup["checkpoints"]) > 1:
        early = results["checkpoints"][setup["checkpoints"][0]]["conditions"]
        lines += [f"## The early checkpoint `{setup['checkpoints'][0]}`", "", *departures_table(early, driving), ""]
    lines += ["## Figures", ""]
    for name in sorted(p.name for p in record.glob("*.png")):
        lines += [figure(name), ""]
    return "\n".join(lines)


def dagger_page(record: Path) -> str:
    """``docs/results/dagger.md``: the data aggregation comparison of the record's ``make dagger`` run."""
    results = _load(record, "results.json")
    settings, timing = results["settings"], results["timing"]
    return "\n".join(
        [
            f"# Results: `make {record.name}`",
            "",
            f"Generated by `make readme`: strategies {', '.join(settings['strategies'])}. "
            f"Wall time on this machine: **{_minutes(timing['seconds'])}**{_invocations(timing)}.",
            "",
            *dagger_findings(results),
            "",
            *dagger_table(results),
            "",
            *fit_section(results),
            f"![dagger]({record.name}/{DAGGER_FIGURE})",
            "",
            f"![dagger: expert burden]({record.name}/{DAGGER_BURDEN_FIGURE})",
            "",
        ]
    )


def replace_block(text: str, name: str, body: str, where: Path) -> str:
    begin, end = _marker(name, "begin"), _marker(name, "end")
    if begin not in text or end not in text:
        raise SystemExit(f"error: {where} has no {begin} ... {end} markers")
    head, rest = text.split(begin, 1)
    return f"{head}{begin}\n{body}\n{end}{rest.split(end, 1)[1]}"


def generated(readme: Path) -> dict[Path, str]:
    """Every file the records give: path -> text (the README with its generated blocks replaced)."""
    results = readme.parent / RESULTS
    files = {}
    for record in sorted(p.parent for p in results.glob("*/results.json")):
        page = results_page if "setup" in _load(record, "results.json") else dagger_page
        files[results / f"{record.name}.md"] = page(record)
    demo = results / HEADLINE_RUN
    text = readme.read_text()
    if (demo / "results.json").is_file():
        text = replace_block(text, HEADLINE, headline(demo, readme.parent), readme)
    experiment = results / EXPERIMENT_RUN
    if (experiment / "results.json").is_file():
        text = replace_block(text, EXPERIMENT_RUN, experiment_block(experiment, readme.parent), readme)
    records = (results / dagger_record(run) for run in (HEADLINE_RUN, EXPERIMENT_RUN))
    if daggers := [record for record in records if (record / "results.json").is_file()]:
        text = replace_block(text, DAGGER, dagger_block(daggers, readme.parent), readme)
    files[readme] = text
    return files


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m caril_policy.evaluation.reporting.readme", description=__doc__)
    parser.add_argument("--readme", type=Path, default=Path("README.md"))
    parser.add_argument("--run", action="append", default=[], help="NAME=DIR of a make demo / experiment run")
    args = parser.parse_args(argv)
    runs = {}
    for item in args.run:
        name, _, directory = item.partition("=")
        if not name or not (Path(directory) / "eval" / "results.json").is_file():
            parser.error(f"--run {item}: expected NAME=DIR with DIR/eval/results.json (run make demo first)")
        runs[name] = Path(directory)
    for name, run_dir in runs.items():
        store_records(name, run_dir, args.readme.parent / RESULTS)
    files = generated(args.readme)
    for path, text in files.items():
        path.write_text(text + ("" if text.endswith("\n") else "\n"))
    print("wrote " + ", ".join(str(path) for path in files))
    return 0


if __name__ == "__main__":
    sys.exit(main())
