"""LeRobot's lerobot-dataset-viz on a CARIL dataset: a Rerun recording of one episode, saved offline.

Needs the ``viz`` extra (rerun-sdk), which ``make install`` installs.
"""

import re
import subprocess
import sys
from pathlib import Path

from rerun.experimental import RrdReader

from tests.test_data_support import write_raw_dataset


def test_dataset_viz_saves_a_recording_of_one_episode(tmp_path):
    dataset = write_raw_dataset(tmp_path / "raw", towns={"town_a": 2}, frames=12)
    command = [
        str(Path(sys.executable).parent / "lerobot-dataset-viz"), "--repo-id", "local/raw", "--root", str(dataset.root),
        "--episode-index", "1", "--save", "1", "--output-dir", str(tmp_path / "viz"), "--num-workers", "0",
    ]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    store = RrdReader(tmp_path / "viz" / "local_raw_episode_1.rrd").store()
    assert set(store.schema().entity_paths()) == {"/observation.images.front", "/action"}
    summary = str(store.summary())  # a line per chunk: "<entity> rows=<n> ..."; rerun may split an entity
    for entity in ("/observation.images.front", "/action"):
        rows = sum(int(n) for n in re.findall(rf"{re.escape(entity)} rows=(\d+) ", summary))
        assert rows == 12, summary  # the 12 frames of one episode
