"""Small OpenCV drawing helpers shared by the BEV and camera renderers (headless, no display).

Images are ``uint8`` BGR arrays ``(H, W, 3)``; colours passed in are BGR tuples.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from labelfactory.errors import DataError
from labelfactory.imageio import write_image
from labelfactory.viz.colors import BACKGROUND_RGB, legend_order, rgb_to_bgr, source_bgr, source_family

FONT = cv2.FONT_HERSHEY_SIMPLEX
#: Height in pixels of one header line (title or legend).
HEADER_LINE_PX = 22
_WHITE = (255, 255, 255)
_BLACK = (0, 0, 0)


def put_label(img: np.ndarray, text: str, org: tuple[int, int], color: tuple[int, int, int], scale: float = 0.4) -> None:
    """Draw ``text`` with its baseline-left at ``org`` (u, v) in ``color`` over a white halo,
    so it stays readable on points and image content."""
    org = (int(org[0]), int(org[1]))
    cv2.putText(img, text, org, FONT, scale, _WHITE, 3, cv2.LINE_AA)
    cv2.putText(img, text, org, FONT, scale, color, 1, cv2.LINE_AA)


class LabelPlacer:
    """Writes box names onto ``img`` without overprinting one another.

    Each name goes to the first free spot near its anchor (the spot at the anchor, then one or
    more text lines above or below it, also shifted left by the text's width); a spot is free
    when its rectangle lies inside ``bounds`` ``(u0, v0, u1, v1)`` pixels and overlaps no name
    placed before. A name moved off its anchor gets a thin leader line back to it. A name with no
    free spot is not written (the box itself is drawn) and counted in ``skipped``.
    """

    def __init__(self, img: np.ndarray, scale: float, bounds: tuple[int, int, int, int] | None = None):
        self.img, self.scale = img, scale
        self.bounds = bounds or (0, 0, img.shape[1], img.shape[0])
        self.placed: list[tuple[int, int, int, int]] = []
        self.skipped = 0

    def _free(self, r: tuple[int, int, int, int]) -> bool:
        u0, v0, u1, v1 = self.bounds
        if r[0] < u0 or r[1] < v0 or r[2] > u1 or r[3] > v1:
            return False
        return all(r[2] <= q[0] or q[2] <= r[0] or r[3] <= q[1] or q[3] <= r[1] for q in self.placed)

    def place(self, text: str, anchor: tuple[int, int], color: tuple[int, int, int]) -> bool:
        """Write ``text`` with its baseline-left near ``anchor`` (u, v); False when left out."""
        (tw, th), base = cv2.getTextSize(text, FONT, self.scale, 1)
        step = th + base + 3
        au, av = int(anchor[0]), int(anchor[1])
        for k in range(4):
            for dv in ((0,) if k == 0 else (-k * step, k * step)):
                for du in (0, -tw):
                    u, v = au + du, av + dv
                    rect = (u - 1, v - th - 2, u + tw + 1, v + base + 1)
                    if self._free(rect):
                        self.placed.append(rect)
                        if dv or du:
                            cv2.line(self.img, (au, av), (u + (tw if du else 0), v - th // 2), color, 1, cv2.LINE_AA)
                        put_label(self.img, text, (u, v), color, scale=self.scale)
                        return True
        self.skipped += 1
        return False


def header(width: int, title: str, legend: list[tuple[str, str]]) -> np.ndarray:
    """A white strip with ``title`` on the first line and a legend on the second.

    ``legend``: ``(source, text)`` pairs; each gets a filled swatch in the source's colour.
    Returns ``(2 * HEADER_LINE_PX, width, 3)`` uint8 BGR.
    """
    strip = np.full((2 * HEADER_LINE_PX, width, 3), rgb_to_bgr(BACKGROUND_RGB), dtype=np.uint8)
    cv2.putText(strip, title, (6, HEADER_LINE_PX - 6), FONT, 0.5, _BLACK, 1, cv2.LINE_AA)
    u = 6
    v = 2 * HEADER_LINE_PX - 6
    for source, text in legend:
        cv2.rectangle(strip, (u, v - 11), (u + 14, v + 1), source_bgr(source), -1)
        u += 18
        cv2.putText(strip, text, (u, v), FONT, 0.45, _BLACK, 1, cv2.LINE_AA)
        (tw, _), _ = cv2.getTextSize(text, FONT, 0.45, 1)
        u += tw + 14
    cv2.line(strip, (0, strip.shape[0] - 1), (width - 1, strip.shape[0] - 1), (180, 180, 180), 1)
    return strip


def legend_entries(counts: dict[str, int]) -> list[tuple[str, str]]:
    """``{source: count}`` -> legend ``(source, "source (count)")`` pairs, GT first."""
    return [(s, f"{'GT' if s == 'gt' else s} ({n})") for s, n in counts.items()]


def write_png(path: str | Path, img: np.ndarray) -> Path:
    """Write ``img`` as PNG, creating parent folders; raises :class:`DataError` on failure."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not write_image(path, img):
        raise DataError("could not write PNG", where=path, fix="check the folder is writable and the name ends in .png")
    return path


def clip_segments_to_rect(
    a: np.ndarray, b: np.ndarray, width: float, height: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Liang-Barsky clip of 2D segments to ``[0, width] x [0, height]``.

    ``a``, ``b``: (S, 2) endpoints in pixels. Returns clipped ``a``, ``b`` (S, 2) and ``keep`` (S,)
    bool (False where the segment misses the rectangle). Keeps pixel coordinates bounded, so
    segments that end near the camera's near plane (huge ``uv``) draw correctly.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    d = b - a
    t0 = np.zeros(a.shape[0])
    t1 = np.ones(a.shape[0])
    keep = np.ones(a.shape[0], dtype=bool)
    # p * t <= q for the four half-planes u >= 0, u <= W, v >= 0, v <= H.
    for p, q in ((-d[:, 0], a[:, 0]), (d[:, 0], width - a[:, 0]), (-d[:, 1], a[:, 1]), (d[:, 1], height - a[:, 1])):
        parallel = np.abs(p) < 1e-12
        keep &= ~(parallel & (q < 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(parallel, 0.0, q / np.where(parallel, 1.0, p))
        t0 = np.where(~parallel & (p < 0), np.maximum(t0, r), t0)
        t1 = np.where(~parallel & (p > 0), np.minimum(t1, r), t1)
    keep &= t0 <= t1
    return a + t0[:, None] * d, a + t1[:, None] * d, keep


def box_layer(boxes, names, what: str, where) -> tuple[np.ndarray, np.ndarray]:
    """Validate a set of boxes to draw: ``boxes`` (N, 7) or None, ``names`` (N,) or None.

    Returns float64 boxes (N, 7) and an object array of N names ("" when ``names`` is None).
    Raises :class:`DataError` naming ``where`` on a bad shape, a length mismatch or NaN/inf.
    """
    arr = np.zeros((0, 7)) if boxes is None else np.asarray(boxes, dtype=np.float64)
    if arr.size == 0:
        arr = arr.reshape(0, 7)
    if arr.ndim != 2 or arr.shape[1] < 7:
        raise DataError(f"{what} must have shape (N, 7) [x, y, z, l, w, h, yaw], got {arr.shape}", where=where,
                        fix=f"pass {what} as an (N, 7) array in the box convention")
    arr = arr[:, :7]
    n = np.full(arr.shape[0], "", dtype=object) if names is None else np.asarray(names, dtype=object).reshape(-1)
    if n.shape[0] != arr.shape[0]:
        raise DataError(f"{arr.shape[0]} {what} but {n.shape[0]} names", where=where,
                        fix=f"pass one name per row of {what}")
    if not np.all(np.isfinite(arr)):
        raise DataError(f"{what} hold NaN/inf values", where=where, fix="drop or fix the non-finite boxes upstream")
    return arr, n


def source_layers(
    boxes: np.ndarray, names: np.ndarray, sources, where
) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Split validated boxes by source family, in legend order: ``[(family, boxes, names), ...]``."""
    srcs = np.asarray([] if sources is None else sources, dtype=object).reshape(-1)
    if srcs.shape[0] != boxes.shape[0]:
        raise DataError(f"{boxes.shape[0]} boxes but {srcs.shape[0]} sources", where=where,
                        fix="pass one source string per box")
    families = np.array([source_family(s) for s in srcs], dtype=object)
    return [(fam, boxes[families == fam], names[families == fam]) for fam in legend_order(set(families))]
