"""`python -m synth.contact_sheet OUT.png`: a picture of a few generated clips.

Each row is one clip: three frames, the middle frame with its tracks (green static,
red dynamic, only visible ones), the mover mask and the depth of that frame.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from .generate import eval_seeds, generate_clip


def _label(image: np.ndarray, text: str) -> np.ndarray:
    out = image.copy()
    cv2.putText(out, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                cv2.LINE_AA)
    return out


def clip_row(seed: int, size: tuple[int, int] = (256, 192), num_frames: int = 24) -> np.ndarray:
    """One contact-sheet row [H, 6W, 3] uint8 RGB for the clip of a seed."""
    clip = generate_clip(seed, num_frames=num_frames, image_size=size, num_tracks=300)
    mid = num_frames // 2
    tracked = clip.frames[mid].copy()
    for n in np.flatnonzero(clip.visible[:, mid]):
        colour = (255, 40, 40) if clip.dynamic[n] else (40, 255, 40)
        cv2.circle(tracked, tuple(int(round(v)) for v in clip.tracks[n, mid]), 2, colour, -1)
    mask = np.repeat(clip.masks[mid, :, :, None].astype(np.uint8) * 255, 3, axis=2)
    inv = 1.0 / np.maximum(clip.depth[mid], 1e-3)
    depth = cv2.applyColorMap((255 * inv / inv.max()).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    meta = clip.meta
    tiles = [_label(clip.frames[0], f"{meta['difficulty']}, {meta['trajectory']}"),
             clip.frames[mid], clip.frames[-1], _label(tracked, "tracks"),
             _label(mask, "mover mask"), _label(depth[:, :, ::-1], "inverse depth")]
    return np.concatenate(tiles, axis=1)


def main(argv: list[str] | None = None) -> int:
    """Write the contact sheet; returns the exit code."""
    parser = argparse.ArgumentParser(prog="python -m synth.contact_sheet", description=__doc__)
    parser.add_argument("out", type=Path)
    parser.add_argument("--rows", type=int, default=6)
    args = parser.parse_args(argv)
    sheet = np.concatenate([clip_row(s) for s in eval_seeds(args.rows)], axis=0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), sheet[:, :, ::-1])
    print(f"wrote {args.out} ({sheet.shape[1]}x{sheet.shape[0]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
