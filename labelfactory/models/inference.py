"""Shared inference helper of the teacher and the student."""

from __future__ import annotations

import torch
from torch import nn


def model_device(model: nn.Module) -> torch.device:
    """The device of ``model``'s parameters."""
    return next(model.parameters()).device


@torch.no_grad()
def eval_forward(model: nn.Module, batch):
    """``model(batch)`` in eval mode without gradients, the caller's train/eval mode restored;
    ``batch`` must be on the model's device (:func:`model_device`, ``Batch.to``)."""
    was_training = model.training
    model.eval()
    try:
        return model(batch)
    finally:
        model.train(was_training)
