"""Box coders: boxes <-> the regression codes the models' heads predict, and back.

Boxes are (..., 7) ``(x, y, z, l, w, h, yaw)`` in the lidar frame (:mod:`labelfactory.geometry.boxes`:
metres, z at the box centre, yaw in radians about +z from +x). Two codes:

* :data:`CENTER_CODE` (the teacher's global queries, the student's dense head): the centre's offset
  in cells from a reference position in continuous cell coordinates (a query's cell centre, a
  heatmap peak's integer cell; :mod:`labelfactory.models.grid`), z (m), log sizes (log m), sin/cos
  yaw. :func:`encode_center` / :func:`decode_center`.
* :data:`LOCAL_CODE` (the teacher's local stream): the correction that turns a query box into its
  target, in the query box's own frame and units. :func:`encode_correction` / :func:`apply_correction`.
  The local stream sees footprint-only boxes long side first (:func:`long_side_first`).

The encoders take and return tensors (training targets); the decoders work on whatever the
caller decodes at: :func:`decode_center` on tensors, :func:`apply_correction` on float64 arrays.
"""

from __future__ import annotations

import numpy as np
import torch

from labelfactory.geometry.boxes import normalize_yaw
from labelfactory.models.grid import BEVGrid

#: Centre code: offset (cells) from the reference position, z (m), log sizes, yaw sin/cos.
CENTER_CODE: tuple[str, ...] = ("off_x", "off_y", "z", "log_l", "log_w", "log_h", "sin_yaw", "cos_yaw")
#: Local correction, in the frame of the box it corrects: centre offset along its heading / its
#: length, across / its width, up / its height; log size ratios; sin/cos of the yaw change modulo a
#: half turn (in [-pi/2, pi/2]). The half turn itself is the separate flip logit.
LOCAL_CODE: tuple[str, ...] = ("dx_l", "dy_w", "dz_h", "log_sl", "log_sw", "log_sh", "sin_dyaw", "cos_dyaw")
#: Decoded log sizes are clipped to ±this (sizes within exp(±6) m).
MAX_LOG_SIZE = 6.0


def wrap_angle(a: torch.Tensor | np.ndarray, period: float = 2 * np.pi):
    """Angles wrapped to ``[-period/2, period/2)``."""
    return (a + period / 2) % period - period / 2


def encode_center(boxes: torch.Tensor, reference: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """:data:`CENTER_CODE` (M, 8) of ``boxes`` (M, 7) relative to ``reference`` (M, 2) continuous
    cell coordinates on ``grid``."""
    offset = grid.world_to_cell(boxes[:, :2]) - reference
    return torch.cat([offset, boxes[:, 2:3], torch.log(boxes[:, 3:6]), boxes[:, 6:7].sin(), boxes[:, 6:7].cos()], dim=1)


def decode_center(code: torch.Tensor, reference: torch.Tensor, grid: BEVGrid) -> torch.Tensor:
    """Boxes (..., 7) from :data:`CENTER_CODE` ``code`` (..., >= 8) at ``reference`` (..., 2)
    continuous cell coordinates on ``grid``; sizes clipped to exp(±:data:`MAX_LOG_SIZE`) m. The
    dtype is the inputs' (decode in float64 by passing float64)."""
    centre = grid.cell_to_world(reference + code[..., :2])
    dims = torch.exp(code[..., 3:6].clamp(-MAX_LOG_SIZE, MAX_LOG_SIZE))
    yaw = torch.atan2(code[..., 6], code[..., 7])
    return torch.cat([centre, code[..., 2:3], dims, yaw[..., None]], dim=-1)


def encode_correction(boxes: torch.Tensor, targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The :data:`LOCAL_CODE` correction (M, 8) and the flip target (M,) bool that turn ``boxes`` into
    ``targets`` (both (M, 7)): ``flip`` when the target heading is more than a quarter turn away."""
    d = targets[:, :2] - boxes[:, :2]
    c, s = torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6])
    along, across = d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c
    dyaw = wrap_angle(targets[:, 6] - boxes[:, 6])
    flip = dyaw.abs() > torch.pi / 2
    res = wrap_angle(dyaw, torch.pi)
    offsets = torch.stack([along / boxes[:, 3], across / boxes[:, 4], (targets[:, 2] - boxes[:, 2]) / boxes[:, 5]], dim=1)
    code = torch.cat([offsets, torch.log(targets[:, 3:6] / boxes[:, 3:6]), res.sin()[:, None], res.cos()[:, None]], dim=1)
    return code, flip


def apply_correction(boxes: np.ndarray, correction: np.ndarray, flip: np.ndarray, max_log_scale: float) -> np.ndarray:
    """Apply :data:`LOCAL_CODE` corrections (M, 8) and half-turn ``flip`` (M,) bool to ``boxes`` (M, 7);
    log scales clipped to ±``max_log_scale``. float64 (M, 7)."""
    b = np.asarray(boxes, dtype=np.float64)
    k = np.asarray(correction, dtype=np.float64)
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    along, across = k[:, 0] * b[:, 3], k[:, 1] * b[:, 4]
    out = b.copy()
    out[:, 0] = b[:, 0] + along * c - across * s
    out[:, 1] = b[:, 1] + along * s + across * c
    out[:, 2] = b[:, 2] + k[:, 2] * b[:, 5]
    out[:, 3:6] = b[:, 3:6] * np.exp(np.clip(k[:, 3:6], -max_log_scale, max_log_scale))
    out[:, 6] = normalize_yaw(b[:, 6] + np.arctan2(k[:, 6], k[:, 7]) + np.pi * np.asarray(flip, dtype=bool))
    return out


def long_side_first(boxes, swap, inverse: bool = False):
    """Boxes (M, 7) with length and width exchanged and the yaw turned a quarter turn where ``swap``
    (M,) bool — the same footprint, described along its long side — or back (``inverse``). A float64
    tensor for a tensor, else a float64 array; the yaw stays in ``[-pi, pi)``.

    The local stream sees every box of a class without a full-turn heading (barriers: period pi;
    cones: none) this way round: a barrier's long side is its *width* by the nuScenes convention,
    and a correction learned on cars, whose long side is their length, would otherwise turn unseen
    barriers by up to a quarter turn. Classes with a heading keep their length along it."""
    if isinstance(boxes, torch.Tensor):
        out, swap = boxes.to(torch.float64, copy=True), torch.as_tensor(swap, dtype=torch.bool, device=boxes.device)
    else:
        out, swap = np.array(boxes, dtype=np.float64, copy=True), np.asarray(swap, dtype=bool)
    out[swap, 3], out[swap, 4] = boxes[swap, 4], boxes[swap, 3]
    out[swap, 6] = wrap_angle(out[swap, 6] + (-np.pi / 2 if inverse else np.pi / 2))
    return out
