"""The geometric mask sampler draws i.i.d. Bernoulli masks, independently for each critic."""

from __future__ import annotations

import math

import pytest
import torch as th

from sb3_speq.common.dropout import dropout_, dropped_positions


@pytest.mark.parametrize("p", [1e-3, 0.01, 0.1, 0.25])
def test_mask_rate_matches_p(p: float) -> None:
    n = 2_000_000
    positions = dropped_positions(n, p)
    assert positions.numel() == positions.unique().numel()  # distinct
    assert positions.min() >= 0 and positions.max() < n
    rate = positions.numel() / n
    assert abs(rate - p) < 5 * math.sqrt(p * (1 - p) / n)


def test_mask_is_uniform_over_positions_and_not_clustered() -> None:
    p, n, reps = 0.05, 1000, 400
    counts = th.zeros(n)
    pairs = 0
    for _ in range(reps):
        positions = dropped_positions(n, p)
        counts[positions] += 1
        mask = th.zeros(n, dtype=th.bool)
        mask[positions] = True
        pairs += int((mask[1:] & mask[:-1]).sum())
    # each position dropped with probability p
    assert abs(counts.mean().item() / reps - p) < 0.005
    assert counts.std().item() / reps < 2 * math.sqrt(p * (1 - p) / reps)
    # neighbours independent: P(both dropped) = p^2
    assert abs(pairs / (reps * (n - 1)) - p * p) < 0.0015


@pytest.mark.parametrize("method", ["sparse", "torch"])
def test_dropout_scale_and_independent_masks_per_critic(method: str) -> None:
    x = th.ones(2, 512, 256)
    scale = dropout_(x, 0.1, method)
    assert scale == pytest.approx(1 / 0.9)
    kept = x != 0
    assert abs(kept.float().mean().item() - 0.9) < 0.005
    # critic 0 and critic 1 see different masks with the right overlap: P(both dropped) = p^2
    both = (~kept[0] & ~kept[1]).float().mean().item()
    assert abs(both - 0.01) < 0.002


def test_sparse_dropout_gradient_is_masked() -> None:
    # the critic applies dropout in place to a matmul output; autograd must see the mask
    w = th.ones(8, 64, requires_grad=True)
    h = th.ones(100, 8) @ w
    dropout_(h, 0.3, "sparse")
    h.sum().backward()
    # every weight column receives gradient from the rows where its unit was kept
    kept_rows = (h != 0).sum(dim=0).float()
    th.testing.assert_close(w.grad, kept_rows.expand(8, -1))


def test_pool_draws_independent_masks_at_the_right_rate() -> None:
    from sb3_speq.common.dropout import PositionPool

    pool = PositionPool(numel=5_000, p=0.02, masks_per_draw=16)
    masks = th.zeros(64, 5_000, dtype=th.bool)
    for i in range(64):  # four refills
        positions = pool.next()
        assert positions.numel() == positions.unique().numel()
        assert positions.min() >= 0 and positions.max() < 5_000
        masks[i, positions] = True
    rate = masks.float().mean().item()
    assert abs(rate - 0.02) < 5 * math.sqrt(0.02 * 0.98 / masks.numel())
    # consecutive masks are independent: overlap rate p^2, not p
    overlap = (masks[1:] & masks[:-1]).float().mean().item()
    assert abs(overlap - 0.02**2) < 3e-4
