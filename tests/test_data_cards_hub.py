"""Dataset cards (offline rendering with real numbers) and caril-hub argument checks (no network)."""

from __future__ import annotations

import shutil
import socket
from pathlib import Path

import pytest

from caril_policy.data.hub import cli as hub
from caril_policy.data.hub.cards import card_kwargs, render_dataset_card
from caril_policy.data.hub.pulls import record_pull
from caril_policy.data.metadata import read_caril_metadata
from caril_policy.data.prepare import cli as prepare
from tests.test_data_support import SCALE, write_raw_dataset


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    root = tmp_path_factory.mktemp("cards") / "raw"
    write_raw_dataset(root, towns={"town_a": 2, "town_b": 3}, frames=12)
    return root


@pytest.fixture(scope="module")
def prepared(raw, tmp_path_factory):
    out = tmp_path_factory.mktemp("cards_prep") / "prepared"
    assert prepare.main(["--input", str(raw), "--output", str(out)]) == 0
    return out


@pytest.fixture
def no_network(monkeypatch):
    """Any attempt to open a connection fails the test."""

    def refuse(*args, **kwargs):
        raise AssertionError("network access attempted")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


def test_raw_card_has_the_real_numbers(raw, no_network):
    caril = read_caril_metadata(raw)
    card = str(render_dataset_card(raw, "user/caril-raw", license="cc-by-4.0"))
    assert card.startswith("---\n") and "license: cc-by-4.0" in card and "- LeRobot" in card
    assert "| Frames | 60 |" in card and "| Episodes | 5 |" in card
    assert "| frames | " + " | ".join(str(c) for c in caril["class_histogram"]) + " |" in card
    assert f"| Label scale | {SCALE} " in card
    assert "the paper's ×4 would clip" in card
    assert "| Towns | town_a, town_b |" in card and "| Routes | mixed |" in card
    assert 'LeRobotDataset("user/caril-raw")' in card and "--dataset.repo_id=user/caril-raw" in card
    assert "written by tests/test_data_support.py" in card  # the command that made it
    assert '"total_frames": 60' in card  # LeRobot's own info.json section is kept


def test_prepared_card_describes_the_split(prepared, no_network):
    caril = read_caril_metadata(prepared / "train")
    card = str(render_dataset_card(prepared / "train", "user/caril-train"))
    assert f"| Frames | {caril['frames']} |" in card and f"| Episodes | {caril['episodes']} |" in card
    assert "| frames | " + " | ".join(str(c) for c in caril["class_histogram"]) + " |" in card
    assert "| frames before preprocessing | " + " | ".join(str(c) for c in caril["class_histogram_before"]) in card
    assert "prepared train split" in card and "split by episode" in card
    assert "every kept frame of this split also appears mirrored" in card
    test_card = str(render_dataset_card(prepared / "test", "user/caril-test"))
    assert "no mirrored copies in this split" in test_card


def test_card_kwargs_are_lerobot_card_arguments(raw):
    kwargs = card_kwargs(raw, "user/caril-raw")
    assert set(kwargs) == {"dataset_description", "license", "paper", "citation_bibtex", "url"}
    assert "CARIL" in kwargs["paper"] and kwargs["citation_bibtex"].startswith("@misc{")


def test_card_command_renders_offline(raw, tmp_path, no_network, capsys):
    out = tmp_path / "README.md"
    assert hub.main(["card", "--root", str(raw), "--repo-id", "user/caril-raw", "--output", str(out)]) == 0
    assert "| Frames | 60 |" in out.read_text()


def _error(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        hub.main(argv)
    assert exit_info.value.code == 2
    return capsys.readouterr().err


def test_push_validation(raw, tmp_path, monkeypatch, capsys, no_network):
    monkeypatch.delenv("HF_TOKEN", raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf_home"))  # no stored token either
    monkeypatch.setattr("huggingface_hub.constants.HF_TOKEN_PATH", str(tmp_path / "hf_home" / "token"))
    monkeypatch.setattr("huggingface_hub.constants.HF_STORED_TOKENS_PATH", str(tmp_path / "hf_home" / "stored_tokens"))
    assert "--repo-id must look like user/name" in _error(["push", "--root", str(raw), "--repo-id", "noslash"], capsys)
    assert "is not a valid Hub repo id" in _error(["push", "--root", str(raw), "--repo-id", "user/bad name"], capsys)
    assert "does not exist" in _error(["push", "--root", str(tmp_path / "none"), "--repo-id", "user/x"], capsys)
    assert "not a LeRobot dataset" in _error(["push", "--root", str(tmp_path), "--repo-id", "user/x"], capsys)
    assert "not logged in" in _error(["push", "--root", str(raw), "--repo-id", "user/x"], capsys)
    assert "invalid choice" in _error(["push", "--root", str(raw), "--repo-id", "user/x", "--license", "beer"], capsys)


def test_pull_validation(raw, tmp_path, capsys, no_network):
    (tmp_path / "file").write_text("x")
    assert "is a file" in _error(["pull", "--repo-id", "user/x", "--root", str(tmp_path / "file")], capsys)
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    message = _error(["pull", "--repo-id", "user/x", "--root", str(busy)], capsys)
    assert "exists and is not a complete dataset" in message and "--overwrite" in message
    message = _error(["pull", "--repo-id", "user/x", "--root", str(busy), "--overwrite"], capsys)
    assert "is not a LeRobot dataset; refusing to replace it" in message
    assert (busy / "notes.txt").read_text() == "mine"
    assert "--repo-id must look like user/name" in _error(["pull", "--repo-id", "x", "--root", str(busy)], capsys)


@pytest.fixture
def offline(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_OFFLINE", True)


@pytest.fixture
def pulled(raw, tmp_path) -> Path:
    """A copy of ``raw`` recorded as pulled from user/caril-raw at revision v3.0, as ``caril-hub pull`` leaves it."""
    root = tmp_path / "pulled"
    shutil.copytree(raw, root)
    record_pull(root, "user/caril-raw", "v3.0")
    return root


def test_pull_of_a_complete_root_needs_no_network(pulled, offline, capsys, no_network):
    assert hub.main(["pull", "--repo-id", "user/caril-raw", "--root", str(pulled)]) == 0
    assert hub.main(["pull", "--repo-id", "user/caril-raw", "--root", str(pulled), "--revision", "v3.0"]) == 0
    out = capsys.readouterr().out
    assert "already complete, loaded without downloading" in out and "60 frames" in out


def test_pull_refuses_a_root_holding_another_dataset_or_revision(raw, pulled, offline, capsys, no_network):
    before = {p: p.stat().st_mtime_ns for p in [*raw.rglob("*"), *pulled.rglob("*")]}
    message = _error(["pull", "--repo-id", "someuser/other", "--root", str(pulled)], capsys)
    assert f"--root {pulled} holds user/caril-raw, not someuser/other; pass --overwrite" in message
    message = _error(["pull", "--repo-id", "user/caril-raw", "--root", str(pulled), "--revision", "v2.1"], capsys)
    assert "holds user/caril-raw at revision v3.0, not v2.1; pass --overwrite to download that revision" in message
    message = _error(["pull", "--repo-id", "user/caril-raw", "--root", str(raw)], capsys)  # written locally
    assert f"--root {raw} already holds a dataset that caril-hub did not pull" in message
    assert "may not be user/caril-raw; pass --overwrite to replace it" in message
    assert {p: p.stat().st_mtime_ns for p in [*raw.rglob("*"), *pulled.rglob("*")]} == before  # nothing touched


def test_pull_reports_an_incomplete_root(raw, tmp_path, capsys, no_network):
    partial = tmp_path / "partial"
    shutil.copytree(raw, partial)
    next((partial / "data").glob("*/*.parquet")).unlink()
    message = _error(["pull", "--repo-id", "user/x", "--root", str(partial)], capsys)
    assert "is incomplete: 1 data file(s) missing" in message


def test_pull_offline_fails_cleanly(tmp_path, offline, capsys, no_network):
    root = tmp_path / "new"
    assert hub.main(["pull", "--repo-id", "user/absent", "--root", str(root)]) == 1
    assert "cannot reach the Hub" in capsys.readouterr().err
    assert not root.exists()  # no half-made root left behind
