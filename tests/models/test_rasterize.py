"""Box rasterisation against brute-force point-in-rotated-box over cell centres; masked max-pool."""

from __future__ import annotations

import numpy as np
import torch

from labelfactory.geometry.boxes import points_in_boxes
from labelfactory.models.grid import BEVGrid
from labelfactory.models.rasterize import box_cells, box_max_pool, rasterize_boxes

GRID = BEVGrid.tiny()


def brute_force(boxes: np.ndarray, grid: BEVGrid) -> np.ndarray:
    """(N, H, W): cell centres inside each box (geometry.points_in_boxes in BEV) or the centre's cell."""
    H, W = grid.shape
    centres = grid.cell_centers(torch.float64).reshape(-1, 2).numpy()
    masks = np.zeros((len(boxes), H, W), bool)
    for k, b in enumerate(boxes):
        pts = np.c_[centres, np.full(len(centres), b[2])]
        masks[k] = points_in_boxes(pts, b[None])[0].reshape(H, W)
        cx, cy = np.floor(grid.world_to_cell(b[:2])).astype(int)
        if 0 <= cx < W and 0 <= cy < H:
            masks[k, cy, cx] = True
    return masks


def test_matches_brute_force_on_random_rotated_boxes():
    rng = np.random.default_rng(3)
    n = 60
    boxes = np.c_[rng.uniform(-14, 14, (n, 2)), rng.uniform(-2, 0, n), rng.uniform(0.2, 9, (n, 2)), np.ones(n),
                  rng.uniform(-np.pi, np.pi, n)]
    got = rasterize_boxes(torch.from_numpy(boxes), GRID).numpy()
    np.testing.assert_array_equal(got, brute_force(boxes, GRID))
    assert got.any(axis=(1, 2)).sum() > n // 2  # most boxes overlap the grid; the test is not vacuous


def test_border_boxes_are_cropped_and_outside_boxes_are_empty():
    boxes = np.array([
        [-12.8, 0.0, 0.0, 4.0, 2.0, 1.0, 0.4],  # centred on the left border
        [12.7, 12.7, 0.0, 3.0, 3.0, 1.0, 0.0],  # in the top-right corner cell
        [30.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.0],  # entirely outside
    ])
    got = rasterize_boxes(torch.from_numpy(boxes), GRID).numpy()
    np.testing.assert_array_equal(got, brute_force(boxes, GRID))
    assert got[0].any() and got[1, 31, 31] and not got[2].any()
    assert box_cells(torch.from_numpy(boxes), GRID).counts().tolist()[2] == 0


def test_tiny_boxes_cover_their_centre_cell():
    boxes = np.array([[0.33, -0.21, 0.0, 0.1, 0.1, 0.1, 0.7], [5.05, 5.05, 0.0, 0.05, 0.3, 0.2, 0.0]])
    got = rasterize_boxes(torch.from_numpy(boxes), GRID).numpy()
    assert got.sum(axis=(1, 2)).tolist() == [1, 1]
    assert got[0, 15, 16] and got[1, 22, 22]


def test_axis_aligned_box_covers_expected_cells():
    # 3.2 m x 1.6 m centred on a cell corner: the 4 x 2 cells whose centres lie within.
    box = np.array([[0.0, 0.0, 0.0, 3.2, 1.6, 1.0, 0.0]])
    got = rasterize_boxes(torch.from_numpy(box), GRID)[0]
    rows, cols = torch.nonzero(got, as_tuple=True)
    assert sorted(set(rows.tolist())) == [15, 16] and sorted(set(cols.tolist())) == [14, 15, 16, 17]


def test_box_max_pool_matches_dense_and_is_differentiable():
    torch.manual_seed(0)
    bev = torch.randn(2, 3, *GRID.shape, dtype=torch.float64, requires_grad=True)
    boxes = torch.tensor([[0.0, 0.0, 0, 4, 2, 1, 0.5], [5, -3, 0, 1, 1, 1, 0], [40, 0, 0, 1, 1, 1, 0]], dtype=torch.float64)
    batch_index = torch.tensor([0, 1, 1])
    cells = box_cells(boxes, GRID)
    pooled, has = box_max_pool(bev, cells, batch_index)
    masks = cells.dense(GRID)
    for k in range(2):
        expected = bev[batch_index[k]][:, masks[k]].max(dim=1).values
        torch.testing.assert_close(pooled[k], expected)
    assert has.tolist() == [True, True, False] and pooled[2].abs().sum() == 0
    pooled[:2].sum().backward()
    assert int((bev.grad != 0).sum()) == 6  # one arg-max cell per channel and box
