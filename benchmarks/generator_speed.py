"""Generator throughput: clips per second at the training setting and a few others.

`python benchmarks/generator_speed.py [--clips N] [--json OUT]` prints a table and
writes JSON. Single process, one thread for OpenCV, so the number is per CPU core.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from datetime import date
from pathlib import Path

import cv2

import synth

SETTINGS = (
    ("training (256x192, 24 frames, 1024 tracks)", dict(image_size=(256, 192), num_frames=24)),
    ("tracks only (render=False)", dict(image_size=(256, 192), num_frames=24, render=False)),
    ("evaluation (384x288, 48 frames, 1024 tracks)", dict(image_size=(384, 288), num_frames=48)),
)


def measure(clips: int, **options) -> dict:
    """Generate `clips` training clips with the given options; returns timing stats."""
    times = []
    for i in range(clips):
        start = time.perf_counter()
        synth.generate_clip(synth.train_seed(10_000 + i), num_tracks=1024, **options)
        times.append(time.perf_counter() - start)
    total = sum(times)
    return dict(
        clips=clips,
        seconds=total,
        clips_per_s=clips / total,
        median_s=sorted(times)[len(times) // 2],
        max_s=max(times),
    )


def main() -> None:
    """Run the settings, print the table, write JSON."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--clips", type=int, default=20)
    parser.add_argument(
        "--json", type=Path, default=Path("benchmarks/results/generator_speed.json")
    )
    args = parser.parse_args()
    cv2.setNumThreads(1)
    rows = []
    print(f"{'setting':48s} {'clips/s':>8s} {'median s':>9s} {'max s':>7s}")
    for name, options in SETTINGS:
        clips = args.clips if options.get("image_size") == (256, 192) else max(args.clips // 4, 2)
        stats = measure(clips, **options)
        rows.append(dict(setting=name, **stats))
        print(
            f"{name:48s} {stats['clips_per_s']:8.2f} {stats['median_s']:9.2f} {stats['max_s']:7.2f}"
        )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(
        json.dumps(
            dict(
                date=str(date.today()), machine=platform.node(), cpu=platform.processor(), rows=rows
            ),
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
