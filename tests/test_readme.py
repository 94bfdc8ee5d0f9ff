"""The README and docs/: the README's line budget, its generated results and the results pages equal what
the committed records give, and every relative link points at a file."""

import re
from pathlib import Path

import pytest

from caril_policy.evaluation.reporting.readme import RESULTS, generated

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
BUDGET = 250
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")


def test_the_readme_stays_within_its_line_budget():
    assert len(README.read_text().splitlines()) <= BUDGET


def test_the_demo_record_is_committed():
    assert (ROOT / RESULTS / "demo" / "results.json").is_file(), "run make demo, then make readme"


@pytest.mark.parametrize("path", sorted(generated(README)), ids=lambda p: str(p.relative_to(ROOT)))
def test_generated_files_equal_what_the_records_give(path):
    expected = generated(README)[path]
    assert path.read_text().rstrip("\n") == expected.rstrip("\n"), f"{path} is stale: run make readme"


@pytest.mark.parametrize(
    "page", [README, *sorted((ROOT / "docs").rglob("*.md"))], ids=lambda p: str(p.relative_to(ROOT))
)
def test_relative_links_point_at_files(page):
    for target in LINK.findall(page.read_text()):
        if "://" in target:
            continue
        assert (page.parent / target).exists(), f"{page.relative_to(ROOT)} links to a missing {target}"
