"""What the three training scripts (tracker, depth, segmentation) share: the learning-rate
schedule, a clipped optimizer step and a stop flag raised by SIGTERM / SIGINT."""

from __future__ import annotations

import logging
import math
import signal

import torch

__all__ = ["warmup_cosine", "clipped_step", "StopFlag"]

log = logging.getLogger(__name__)


def warmup_cosine(step: int, warmup_steps: int, steps: int, min_ratio: float) -> float:
    """Learning-rate factor at step: linear warm-up to 1, then cosine down to min_ratio at
    `steps`."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = min(1.0, (step - warmup_steps) / max(1, steps - warmup_steps))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def clipped_step(model: torch.nn.Module, optimizer: torch.optim.Optimizer,
                 loss: torch.Tensor, grad_clip: float) -> float:
    """Backward, clip the gradient norm to grad_clip, and step unless it is not finite (one
    bad batch must not wreck the weights); returns the norm before clipping."""
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    if torch.isfinite(norm):
        optimizer.step()
    return float(norm)


class StopFlag:
    """Raised by SIGTERM / SIGINT (installed by the constructor) so that a training loop
    checkpoints and exits at the end of its step."""

    def __init__(self) -> None:
        self.requested = False
        signal.signal(signal.SIGTERM, self)
        signal.signal(signal.SIGINT, self)

    def __call__(self, signum, frame) -> None:  # noqa: ARG002
        log.warning("signal %d: checkpointing and stopping", signum)
        self.requested = True
