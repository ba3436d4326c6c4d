"""Shared inference helper of the teacher and the student."""

from __future__ import annotations

import torch
from torch import nn


@torch.no_grad()
def eval_forward(model: nn.Module, batch):
    """``model(batch)`` in eval mode without gradients, the caller's train/eval mode restored."""
    was_training = model.training
    model.eval()
    try:
        return model(batch)
    finally:
        model.train(was_training)
