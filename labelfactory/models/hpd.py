"""Heatmap Proposal Distillation (BEVOpen3D, eq. 13).

A *heatmap proposal* is a top-K local maximum of a class heatmap: its BEV centre (the peak cell's
centre, metres), the class-probability vector at that cell ``p`` (C,), its class ``c`` and its peak
confidence ``w = p_c``. Teacher proposals are matched to student proposals greedily: teacher proposals
in order of decreasing confidence each take the nearest still-unmatched student proposal of the same
class within ``radius`` metres. The loss over the matched pairs ``i`` is

    L_HPD = Σ_i w_i [λ_prior ||p_S,i − p_T,i||² + λ_score |p_S,i,c − p_T,i,c|] / Σ_i w_i

with ``w_i`` the teacher's confidence; teacher values are constants, gradients flow into ``p_S``.
Frames are pooled (one sum over all matches of the batch). No match gives a zero loss.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import pyarrow as pa
import torch

from labelfactory.classes import CLASSES
from labelfactory.models.grid import BEVGrid
from labelfactory.models.heatmap import gather_cells, topk_peaks
from labelfactory.schemas.codecs import heatmap_proposals_from_table, heatmap_proposals_table


@dataclass
class HeatmapProposals:
    """Heatmap proposals of one frame: ``centers`` (K, 2) metres, ``probs`` (K, C), ``labels`` (K,)
    int64 class index, ``scores`` (K,) peak confidence (= ``probs[k, labels[k]]``)."""

    centers: torch.Tensor
    probs: torch.Tensor
    labels: torch.Tensor
    scores: torch.Tensor

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    def detach(self) -> "HeatmapProposals":
        return HeatmapProposals(self.centers.detach(), self.probs.detach(), self.labels.detach(), self.scores.detach())

    def to_numpy(self) -> dict[str, np.ndarray]:
        """Plain arrays (for storage): centers (K, 2) float64, probs (K, C) float32, labels, scores."""
        return {
            "centers": self.centers.detach().double().cpu().numpy(),
            "probs": self.probs.detach().float().cpu().numpy(),
            "labels": self.labels.detach().cpu().numpy().astype(np.int64),
            "scores": self.scores.detach().float().cpu().numpy(),
        }

    @classmethod
    def from_numpy(cls, centers: np.ndarray, probs: np.ndarray, labels: np.ndarray, scores: np.ndarray) -> "HeatmapProposals":
        return cls(
            torch.as_tensor(np.asarray(centers, np.float32)).reshape(-1, 2),
            torch.as_tensor(np.asarray(probs, np.float32)),
            torch.as_tensor(np.asarray(labels, np.int64)).reshape(-1),
            torch.as_tensor(np.asarray(scores, np.float32)).reshape(-1),
        )

    def to_table(self, frame_id: str, min_score: float = 0.0, classes: Sequence[str] = CLASSES) -> pa.Table:
        """Rows of ``schemas.HEATMAP_PROPOSALS`` of the proposals scoring above ``min_score``;
        ``classes``: the vocabulary's names in order (the model's ``cfg.vocabulary.classes``)."""
        arrays = self.to_numpy()
        keep = arrays["scores"] > min_score
        return heatmap_proposals_table(frame_id, arrays["centers"][keep], arrays["probs"][keep], arrays["labels"][keep],
                                       arrays["scores"][keep], classes)

    @classmethod
    def from_table(cls, tbl: pa.Table, where: str = "", classes: Sequence[str] = CLASSES) -> "HeatmapProposals":
        """One frame's ``schemas.HEATMAP_PROPOSALS`` rows (inverse of :meth:`to_table`)."""
        return cls.from_numpy(**heatmap_proposals_from_table(tbl, where, classes))


def extract_proposals(
    probs: torch.Tensor, grid: BEVGrid, k: int, kernel: int = 3, min_score: float = 0.0
) -> list[HeatmapProposals]:
    """Top-``k`` heatmap proposals per frame of class probabilities ``probs`` (B, C, H, W) on ``grid``.

    Peaks are chosen on detached values; ``probs`` vectors keep their graph (for the student). Peaks
    with confidence <= ``min_score`` (e.g. the zeros left by max-pool suppression) are dropped.
    """
    peaks = topk_peaks(probs.detach(), k, kernel)
    vectors = gather_cells(probs, peaks.iy, peaks.ix)  # (B, K, C)
    centers = grid.cell_to_world(peaks.cell_centers())  # (B, K, 2)
    out = []
    for b in range(probs.shape[0]):
        keep = peaks.scores[b] > min_score
        out.append(HeatmapProposals(centers[b][keep], vectors[b][keep], peaks.labels[b][keep], peaks.scores[b][keep]))
    return out


def greedy_match(
    t_centers: np.ndarray,
    t_labels: np.ndarray,
    t_scores: np.ndarray,
    s_centers: np.ndarray,
    s_labels: np.ndarray,
    radius: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy nearest-neighbour matching, same class, within ``radius`` (inclusive).

    Teacher proposals are visited by decreasing score (ties: lower index); each takes the nearest
    unmatched student proposal (ties: lower index). Returns (teacher indices, student indices).
    """
    t_centers = np.asarray(t_centers, np.float64).reshape(-1, 2)
    s_centers = np.asarray(s_centers, np.float64).reshape(-1, 2)
    if t_centers.shape[0] == 0 or s_centers.shape[0] == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    dist = np.linalg.norm(t_centers[:, None] - s_centers[None], axis=-1)
    dist[(np.asarray(t_labels)[:, None] != np.asarray(s_labels)[None, :]) | (dist > radius)] = np.inf
    taken = np.zeros(s_centers.shape[0], dtype=bool)
    ti, si = [], []
    for t in np.argsort(-np.asarray(t_scores, np.float64), kind="stable"):
        row = np.where(taken, np.inf, dist[t])
        s = int(np.argmin(row))
        if np.isfinite(row[s]):
            taken[s] = True
            ti.append(int(t))
            si.append(s)
    return np.asarray(ti, np.int64), np.asarray(si, np.int64)


def _host(values: torch.Tensor) -> np.ndarray:
    """A host array of ``values`` (detached, copied off its device): the greedy match runs on the host."""
    return values.detach().cpu().numpy()


def hpd_loss(
    teacher: list[HeatmapProposals],
    student: list[HeatmapProposals],
    radius: float,
    lambda_prior: float = 1.0,
    lambda_score: float = 1.0,
) -> tuple[torch.Tensor, int]:
    """Eq. 13 over a batch: per-frame teacher/student proposals -> (loss scalar, number of matches)."""
    if len(teacher) != len(student):
        raise ValueError(f"{len(teacher)} teacher frames but {len(student)} student frames")
    num = None
    den = 0.0
    matches = 0
    for t, s in zip(teacher, student):
        t_centers, t_labels, t_scores, s_centers, s_labels = (_host(v) for v in (t.centers, t.labels, t.scores, s.centers,
                                                                                   s.labels))
        ti, si = greedy_match(t_centers, t_labels, t_scores, s_centers, s_labels, radius)
        if ti.size == 0:
            continue
        ti_host = torch.from_numpy(ti)
        ti_t, si_t = ti_host.to(s.probs.device), torch.from_numpy(si).to(s.probs.device)
        p_t = t.probs.detach()[ti_t].to(s.probs.dtype)
        p_s = s.probs[si_t]
        c = t.labels[ti_t]
        w = t.scores.detach()[ti_t].to(s.probs.dtype)
        prior = (p_s - p_t).pow(2).sum(dim=1)
        score = (p_s.gather(1, c[:, None]) - p_t.gather(1, c[:, None])).abs().squeeze(1)
        term = (w * (lambda_prior * prior + lambda_score * score)).sum()
        num = term if num is None else num + term
        den += float(torch.from_numpy(t_scores)[ti_host].to(s.probs.dtype).sum())  # = w.sum(), read on the host
        matches += int(ti.size)
    if num is None or den <= 0:
        return torch.zeros((), device=student[0].probs.device if student else None), 0
    return num / den, matches
