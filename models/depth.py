"""The built-in monocular depth network: a small CPU-friendly U-Net predicting log-depth.

Dimensions: B batch, T frames, H x W pixels (fixed 192 x 256 at export), C channels.

Input: RGB in [0, 1], [B, 3, H, W] (the network normalises internally, so the runtime only
divides by 255). Output: log-depth up to an additive constant, [B, H, W]; depth =
exp(output) is z-depth up to one unknown scale per image.

Why log-depth (and not the inverse depth of MiDaS): an additive constant in log-depth is a
single scale in depth, so a prediction converts to depth directly (no unknown shift, as
inverse-depth outputs have), which is what the consistent-video-depth alignment and the
fusion need; errors in log-depth are relative errors, as AbsRel and delta1 measure; and the
far backdrop dome of the outdoor scenes (100+ m) stays a finite, well-conditioned target.
The loss (`models.train_depth`) is the MiDaS scale-and-shift-invariant idea carried into
log space: shift-invariant (median-aligned) L1 on log-depth plus multi-scale gradient
matching of the log-depth residual.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .checkpoint_io import load_weights, save_weights

__all__ = ["DepthNetConfig", "DepthNet", "DEFAULT_DEPTH_CHECKPOINT", "INPUT_SIZE",
           "save_depth_model", "load_depth_model", "predict_log_depth", "predict_depth",
           "onnx_parts"]

DEFAULT_DEPTH_CHECKPOINT = Path(__file__).parent / "checkpoints" / "depth.pt"
INPUT_SIZE = (256, 192)  # (W, H) of the exported network
_MEAN = (0.45, 0.45, 0.45)
_STD = (0.25, 0.25, 0.25)


@dataclass(frozen=True)
class DepthNetConfig:
    """Widths of the U-Net stages (stage i works at 1/2^(i+1) resolution)."""

    widths: tuple[int, ...] = (16, 32, 48, 96, 128)
    input_size: tuple[int, int] = INPUT_SIZE  # (W, H) used for export and prediction


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class _Down(nn.Module):
    """Strided conv + residual conv: [B, cin, h, w] -> [B, cout, h/2, w/2]."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.down = _conv(cin, cout, 2)
        self.conv = nn.Sequential(nn.Conv2d(cout, cout, 3, 1, 1, bias=False),
                                  nn.BatchNorm2d(cout))

    def forward(self, x: Tensor) -> Tensor:
        """[B, cin, h, w] -> [B, cout, h/2, w/2]."""
        x = self.down(x)
        return F.relu(x + self.conv(x))


class _Up(nn.Module):
    """Bilinear x2 upsampling, concatenation with the skip, two convs."""

    def __init__(self, cin: int, cskip: int, cout: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(_conv(cin + cskip, cout), _conv(cout, cout))

    def forward(self, x: Tensor, skip: Tensor) -> Tensor:
        """x [B, cin, h, w], skip [B, cskip, 2h, 2w] -> [B, cout, 2h, 2w]."""
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.conv(torch.cat([x, skip], 1))


class DepthNet(nn.Module):
    """U-Net: RGB [B, 3, H, W] in [0, 1] -> log-depth [B, H, W] (up to an additive constant).

    H and W must be multiples of 2^len(widths) (32 for the default five stages).
    """

    def __init__(self, config: DepthNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or DepthNetConfig()
        w = list(self.config.widths)
        self.register_buffer("mean", torch.tensor(_MEAN).reshape(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_STD).reshape(1, 3, 1, 1), persistent=False)
        self.stem = nn.Sequential(_conv(3, w[0], 2), _conv(w[0], w[0]))
        self.downs = nn.ModuleList(_Down(w[i], w[i + 1]) for i in range(len(w) - 1))
        self.context = nn.Sequential(nn.Conv2d(w[-1], w[-1], 1), nn.ReLU(inplace=True))
        self.ups = nn.ModuleList(_Up(w[i + 1], w[i], w[i]) for i in reversed(range(len(w) - 1)))
        self.head = nn.Sequential(_conv(w[0], w[0]), nn.Conv2d(w[0], 1, 3, 1, 1))

    def forward(self, image: Tensor) -> Tensor:
        """image [B, 3, H, W] RGB in [0, 1] -> log-depth [B, H, W]."""
        x = (image - self.mean) / self.std
        skips = [self.stem(x)]  # [B, w0, H/2, W/2]
        for down in self.downs:
            skips.append(down(skips[-1]))  # [B, w_i, H/2^(i+1), W/2^(i+1)]
        x = skips.pop()
        # Global context (image-level cue for the overall layout): mean over the coarsest grid.
        x = x + self.context(x.mean(dim=(2, 3), keepdim=True))  # [B, w_last, H/32, W/32]
        for up in self.ups:
            x = up(x, skips.pop())
        x = self.head(x)  # [B, 1, H/2, W/2]
        x = F.interpolate(x, size=image.shape[-2:], mode="bilinear", align_corners=False)
        return x[:, 0]  # [B, H, W]


def save_depth_model(model: DepthNet, path: str | Path, **extra) -> None:
    """Write the weights and config (no optimizer) to path."""
    save_weights(model, path, **extra)


def load_depth_model(path: str | Path = DEFAULT_DEPTH_CHECKPOINT) -> DepthNet:
    """The depth network saved at path (`save_depth_model` file or training checkpoint), eval."""
    return load_weights(path, DepthNet, DepthNetConfig)


def _to_input(frames: np.ndarray, size: tuple[int, int],
              device: torch.device | None = None) -> Tensor:
    """frames [T, H, W, 3] uint8 -> [T, 3, h, w] float32 in [0, 1] at size (w, h), on device."""
    x = torch.from_numpy(np.ascontiguousarray(frames)).to(device)
    x = x.permute(0, 3, 1, 2).float() / 255.0
    if tuple(x.shape[-2:]) != (size[1], size[0]):
        x = F.interpolate(x, size=(size[1], size[0]), mode="bilinear", align_corners=False,
                          antialias=True)
    return x


@torch.inference_mode()
def predict_log_depth(frames: np.ndarray, model: DepthNet, batch: int = 8) -> np.ndarray:
    """frames [T, H, W, 3] uint8 RGB -> log-depth [T, H, W] float32 (any resolution in/out)."""
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be [T, H, W, 3], got {frames.shape}")
    model.eval()
    device = next(model.parameters()).device
    H, W = frames.shape[1:3]
    out = []
    for i in range(0, len(frames), batch):
        x = _to_input(frames[i:i + batch], model.config.input_size, device)
        y = model(x)[:, None]  # [b, 1, h, w]
        if tuple(y.shape[-2:]) != (H, W):
            y = F.interpolate(y, size=(H, W), mode="bilinear", align_corners=False)
        out.append(y[:, 0].cpu().numpy())
    return np.concatenate(out).astype(np.float32)


def predict_depth(frames: np.ndarray, model: DepthNet | None = None,
                  batch: int = 8) -> np.ndarray:
    """frames [T, H, W, 3] uint8 RGB -> relative depth [T, H, W] float32 (larger = farther,
    one unknown scale per frame; each frame normalised to median 1)."""
    model = model or load_depth_model()
    log_depth = predict_log_depth(frames, model, batch)
    log_depth = log_depth - np.median(log_depth.reshape(len(log_depth), -1), axis=1)[:, None, None]
    return np.exp(log_depth).astype(np.float32)


def onnx_parts(checkpoint: str | Path | DepthNet = DEFAULT_DEPTH_CHECKPOINT) -> list:
    """The depth network as one `export.parts.OnnxPart` named "depth" (dynamic batch axis)."""
    from export.parts import OnnxPart

    model = checkpoint if isinstance(checkpoint, DepthNet) else load_depth_model(checkpoint)
    model = model.eval()
    W, H = model.config.input_size
    gen = torch.Generator().manual_seed(0)
    example = (torch.rand(2, 3, H, W, generator=gen),)
    meta = dict(input_size=[W, H], layout="NCHW", color="RGB", input_scale=1.0 / 255.0,
                mean=[0.0, 0.0, 0.0], std=[1.0, 1.0, 1.0], output="log_depth",
                note="input RGB/255 in [0, 1] (normalisation is inside the graph); output "
                     "log z-depth up to an additive constant: depth = exp(output) * scale")
    return [OnnxPart(name="depth", module=model, example_inputs=example, input_names=["image"],
                     output_names=["log_depth"],
                     dynamic_axes={"image": {0: "B"}, "log_depth": {0: "B"}},
                     tolerance={"log_depth": 1e-3}, meta=meta)]
