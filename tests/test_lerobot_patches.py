"""CARIL's changes to LeRobot's and datasets' code: pinned to the installed versions; all but one only faster."""

from __future__ import annotations

import datasets
import datasets.features.features as features_module
import lerobot.datasets.io_utils as io_utils
import pyarrow.parquet as pq
import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.aggregate import aggregate_datasets
from lerobot.datasets.dataset_reader import DatasetReader

from caril_policy.dagger.aggregated_dataset import write_base
from caril_policy.data.metadata import DAGGER_SCORE_KEY
from caril_policy.frame_cache import BUDGET_ENV, attach_frame_cache, build_frame_cache
from caril_policy.lerobot_patches import (
    PINNED,
    PinnedSource,
    hf_datasets_cache,
    lerobot_speedups,
    patch_applies,
    quiet_datasets,
)
from tests.synthetic import write_steering_dataset
from tests.test_data_support import record_small_dataset

PINNED_CASES = [(name, pinned) for name, sources in PINNED.items() for pinned in sources]


@pytest.mark.parametrize(("patch", "pinned"), PINNED_CASES, ids=[f"{n}:{p.target}" for n, p in PINNED_CASES])
def test_every_patched_source_is_the_pinned_one(patch, pinned):
    assert pinned.current_sha256() == pinned.sha256, (
        f"{pinned.target} changed in the installed lerobot/datasets: re-check the {patch!r} patch in "
        f"caril_policy/lerobot_patches.py against the new code, then update its hash"
    )


def test_a_patch_whose_source_changed_is_skipped_with_a_warning(monkeypatch):
    monkeypatch.setitem(PINNED, "changed", (PinnedSource("lerobot.datasets.io_utils:embed_images", "0" * 16),))
    with pytest.warns(RuntimeWarning, match="embed_images differ"):
        assert not patch_applies("changed")
    assert patch_applies("batched_embed_images")


def _tables(root):
    data = pq.read_table(sorted((root / "data").glob("*/*.parquet")))
    episodes = pq.read_table(sorted((root / "meta" / "episodes").glob("*/*.parquet")))
    return data, episodes


def test_speedups_write_the_same_dataset(tmp_path):
    originals = (io_utils.embed_images, features_module.Features.__init__)
    record_small_dataset(tmp_path / "plain", speedups=False)
    record_small_dataset(tmp_path / "fast", speedups=True)
    (plain_data, plain_eps), (fast_data, fast_eps) = _tables(tmp_path / "plain"), _tables(tmp_path / "fast")
    assert plain_data.equals(fast_data)  # image bytes included
    assert plain_eps.equals(fast_eps)
    assert plain_data.column("task_index").to_pylist() == [0] * 7 + [1] * 7 + [0] * 7
    for name in ("info.json", "stats.json"):
        assert (tmp_path / "plain" / "meta" / name).read_text() == (tmp_path / "fast" / "meta" / name).read_text()
    assert (io_utils.embed_images, features_module.Features.__init__) == originals  # put back after the block


def test_speedups_aggregate_the_same_dataset(tmp_path):
    record_small_dataset(tmp_path / "a", speedups=True)
    record_small_dataset(tmp_path / "b", speedups=True)
    roots = [tmp_path / "a", tmp_path / "b"]
    aggregate_datasets(["x/a", "x/b"], "x/plain", roots=roots, aggr_root=tmp_path / "plain")
    with lerobot_speedups(), hf_datasets_cache(tmp_path / "cache"):
        aggregate_datasets(["x/a", "x/b"], "x/fast", roots=roots, aggr_root=tmp_path / "fast")
    (plain_data, plain_eps), (fast_data, fast_eps) = _tables(tmp_path / "plain"), _tables(tmp_path / "fast")
    assert plain_data.equals(fast_data) and plain_eps.equals(fast_eps)
    assert len(LeRobotDataset("x/fast", root=tmp_path / "fast")) == 42


def test_linear_features_init_builds_the_same_features(tmp_path):
    record_small_dataset(tmp_path / "ds", speedups=False)
    schema = pq.read_schema(next((tmp_path / "ds" / "meta" / "episodes").glob("*/*.parquet")))
    plain = datasets.Features.from_arrow_schema(schema)
    with lerobot_speedups():
        fast = datasets.Features.from_arrow_schema(schema)
        nested = datasets.Features({"a": [datasets.Value("int32")], "img": datasets.Image()})
    assert dict(plain) == dict(fast) and plain._column_requires_decoding == fast._column_requires_decoding
    assert isinstance(nested["a"], datasets.List) and nested._column_requires_decoding == {"a": False, "img": True}
    assert len(plain) > 50  # the many-column case the fix is for


def test_datasets_cache_and_progress_bars_inside_the_block(tmp_path):
    record_small_dataset(tmp_path / "ds", speedups=True)
    datasets.enable_progress_bars()
    with hf_datasets_cache(tmp_path / "cache") as cache:
        LeRobotDataset("x/ds", root=tmp_path / "ds")  # LeRobot re-enables the bars after each parquet load
        assert any(cache.rglob("*.arrow")), "datasets wrote its Arrow cache elsewhere"
        assert not datasets.is_progress_bar_enabled()
    assert not cache.exists()
    assert datasets.is_progress_bar_enabled()
    with quiet_datasets():
        assert not datasets.is_progress_bar_enabled()


# ----------------------------------------------------------------------------------------------
# the frame cache of lerobot-train


def _lerobot_items(dataset, indices):
    return [DatasetReader.get_item(dataset.reader, i) for i in indices]  # LeRobot's own reader


def _assert_same_items(cached, plain):
    for a, b in zip(cached, plain, strict=True):
        assert a.keys() == b.keys()
        assert a["task"] == b["task"]
        for key, value in b.items():
            if key != "task":  # dtype and every value, NaN as NaN
                torch.testing.assert_close(a[key], value, rtol=0, atol=0, equal_nan=True, msg=key)


def test_cached_items_are_lerobots_items(steering_dataset):
    dataset = LeRobotDataset("local/synthetic", root=steering_dataset.root, return_uint8=True)
    indices = list(range(len(dataset)))
    plain = _lerobot_items(dataset, indices)
    assert attach_frame_cache(dataset, budget_bytes=2**30)
    _assert_same_items([dataset[i] for i in indices], plain)
    dataset.set_image_transforms(lambda image: image.flip(-1))  # LeRobot's transforms still apply
    _assert_same_items([dataset[i] for i in indices[:5]], _lerobot_items(dataset, indices[:5]))
    assert not torch.equal(dataset[0]["observation.images.front"], plain[0]["observation.images.front"])


@pytest.mark.parametrize("return_uint8", [True, False])
def test_cached_video_items_are_lerobots_items(tmp_path, return_uint8):
    videos = write_steering_dataset(tmp_path / "videos", episodes=2, frames=6, size=32, use_videos=True)
    dataset = LeRobotDataset("local/synthetic", root=videos.root, return_uint8=return_uint8)
    plain = _lerobot_items(dataset, range(len(dataset)))
    assert plain[0]["observation.images.front"].dtype == (torch.uint8 if return_uint8 else torch.float32)
    assert attach_frame_cache(dataset, budget_bytes=2**30)
    _assert_same_items([dataset[i] for i in range(len(dataset))], plain)


def test_cached_episode_subset_and_worker_processes(steering_dataset):
    dataset = LeRobotDataset("local/synthetic", root=steering_dataset.root, episodes=[1, 3])
    plain = _lerobot_items(dataset, range(len(dataset)))
    assert attach_frame_cache(dataset, budget_bytes=2**30)
    loader = torch.utils.data.DataLoader(dataset, batch_size=8, num_workers=1, multiprocessing_context="spawn")
    batches = list(loader)
    assert torch.equal(torch.cat([b["index"] for b in batches]), torch.stack([p["index"] for p in plain]))
    images = torch.cat([b["observation.images.front"] for b in batches])
    assert torch.equal(images, torch.stack([p["observation.images.front"] for p in plain]))


def test_an_unscored_dagger_aggregate_is_cached(steering_dataset, tmp_path):
    write_base(steering_dataset.root, tmp_path / "base", "local/base")  # caril-dagger's round 0: scores NaN
    dataset = LeRobotDataset("local/base", root=tmp_path / "base")
    plain = _lerobot_items(dataset, range(len(dataset)))
    assert all(torch.isnan(item[DAGGER_SCORE_KEY]).all() for item in plain)
    assert attach_frame_cache(dataset, budget_bytes=2**30)
    _assert_same_items([dataset[i] for i in range(len(dataset))], plain)


def test_frame_cache_declines_what_it_cannot_serve(steering_dataset, monkeypatch):
    cache, why = build_frame_cache(steering_dataset, budget_bytes=1000)
    assert cache is None and "over the budget" in why
    temporal = LeRobotDataset("local/synthetic", root=steering_dataset.root, delta_timestamps={"action": [0, 0.1]})
    cache, why = build_frame_cache(temporal, budget_bytes=2**30)
    assert cache is None and "delta_timestamps" in why
    monkeypatch.setenv(BUDGET_ENV, "0")
    dataset = LeRobotDataset("local/synthetic", root=steering_dataset.root)
    assert not attach_frame_cache(dataset)
    assert "get_item" not in vars(dataset.reader)
