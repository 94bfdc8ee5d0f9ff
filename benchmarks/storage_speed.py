"""PNG or video for the camera: dataset size, recording speed and training data time, per image size.

For each image size the same plan (seeds, noise, steering range 30 degrees) is recorded twice with
``caril-collect --workers 2``, ``--storage png`` and ``--storage video`` (LeRobot's encoder, its
defaults: AV1, yuv420p, GOP 2, CRF 30), then trained on with the real ``lerobot-train`` (the quickstart
config) to read LeRobot's ``data_s``, through LeRobot's own reader (``CARIL_FRAME_CACHE_GB=0``) and
through CARIL's frame cache (the default; its build time is in the log, not in ``data_s``). Both
recordings hold the same frames, so the video's loss is measured against the PNG (lossless) frames:
PSNR and mean absolute error over every 10th frame::

    .venv/bin/python benchmarks/storage_speed.py --threads 1
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

from record_speed import machine
from train_speed import BIN, train

TRAIN = {"steps": 60, "log_freq": 15, "args": []}


def record(root: Path, image: int, storage: str, episodes: int) -> tuple[int, float]:
    """Frames written and wall seconds of one caril-collect run."""
    from lerobot.datasets import LeRobotDataset

    command = [str(BIN / "caril-collect"), "--output", str(root), "--image-size", str(image), "--storage", storage]
    command += ["--episodes", str(episodes), "--steering-range", "30", "--workers", "2"]
    started = time.perf_counter()
    subprocess.run(command, check=True, capture_output=True)
    seconds = time.perf_counter() - started
    return LeRobotDataset("local/x", root=root).meta.total_frames, seconds


def camera_megabytes(root: Path) -> float:
    """Bytes the dataset holds on disk (parquet data + videos), in MB."""
    return sum(p.stat().st_size for part in ("data", "videos") for p in (root / part).rglob("*") if p.is_file()) / 1e6


def video_loss(png: Path, video: Path) -> tuple[float, float]:
    """PSNR [dB] and mean absolute error [0-255] of the video frames against the same PNG frames."""
    import torch
    from lerobot.datasets import LeRobotDataset

    a = LeRobotDataset("local/png", root=png, return_uint8=True)
    b = LeRobotDataset("local/video", root=video, return_uint8=True)
    (key,) = a.meta.camera_keys
    indices = range(0, len(a), 10)
    # PNG items are float in [0, 1] (LeRobot's ToTensor), video items uint8 (return_uint8)
    lossless = torch.stack([(a[i][key] * 255).round() for i in indices])
    lossy = torch.stack([b[i][key].float() for i in indices])
    error = lossy - lossless
    return float(10 * torch.log10(255**2 / error.pow(2).mean())), float(error.abs().mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="64,160")
    parser.add_argument("--episodes", type=int, default=2, help="per (town, route)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (OMP_NUM_THREADS)")
    args = parser.parse_args()
    threads = {} if args.threads is None else {"OMP_NUM_THREADS": str(args.threads)}
    print(f"{machine()}, torch threads: {args.threads or 'default'}", flush=True)
    columns = "image | storage | frames | MB on disk | kB/frame | recording frames/s | reader | cache build s"
    print(f"| {columns} | data_s | updt_s |")
    print("|---|---|---|---|---|---|---|---|---|---|", flush=True)
    with tempfile.TemporaryDirectory(prefix="caril-storage-speed-") as work:
        for image in (int(s) for s in args.sizes.split(",")):
            for storage in ("png", "video"):
                root = Path(work) / f"{storage}{image}"
                frames, seconds = record(root, image, storage, args.episodes)
                size = camera_megabytes(root)
                for reader, env in {"LeRobot's": {"CARIL_FRAME_CACHE_GB": "0"}, "frame cache": {}}.items():
                    update, data, build = train(root, TRAIN, {**env, **threads}, 0)
                    print(
                        f"| {image}x{image} | {storage} | {frames} | {size:.1f} | {1e3 * size / frames:.2f} | "
                        f"{frames / seconds:.0f} | {reader} | {'-' if build is None else build} | {data:.4f} | "
                        f"{update:.4f} |",
                        flush=True,
                    )
            psnr, mae = video_loss(Path(work) / f"png{image}", Path(work) / f"video{image}")
            print(f"| {image}x{image} | video against PNG: PSNR {psnr:.1f} dB, mean abs error {mae:.2f} / 255 |")


if __name__ == "__main__":
    main()
