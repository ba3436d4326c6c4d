"""2D sinusoidal positional encoding properties."""

from __future__ import annotations

import pytest
import torch

from labelfactory.models.posenc import bev_positional_encoding, sinusoidal_2d


def test_shape_bounds_and_determinism():
    pe = bev_positional_encoding((32, 32), 16)
    assert pe.shape == (16, 32, 32)
    assert pe.abs().max() <= 1.0
    assert torch.equal(pe, bev_positional_encoding((32, 32), 16))


def test_distinct_per_cell():
    pe = bev_positional_encoding((32, 40), 16).flatten(1).T  # (H*W, dim)
    d = torch.cdist(pe, pe) + torch.eye(pe.shape[0]) * 1e9
    assert float(d.min()) > 1e-3


def test_matches_cell_centres_and_axis_halves():
    cxy = torch.tensor([[3.5, 7.5]])
    pe = bev_positional_encoding((16, 16), 8)
    torch.testing.assert_close(sinusoidal_2d(cxy, 8, (16, 16))[0], pe[:, 7, 3])
    # The first half encodes x only, the second half y only.
    a, b = sinusoidal_2d(torch.tensor([[1.0, 2.0], [1.0, 9.0]]), 8, (16, 16))
    assert torch.equal(a[:4], b[:4]) and not torch.equal(a[4:], b[4:])


def test_dim_must_be_multiple_of_four():
    with pytest.raises(ValueError):
        sinusoidal_2d(torch.zeros(1, 2), 6, (4, 4))
