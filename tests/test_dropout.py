"""The geometric mask sampler draws i.i.d. Bernoulli masks, independently for each critic."""

from __future__ import annotations

import math

import pytest
import torch as th

from sb3_speq.common.dropout import MaskSampler, dropped_positions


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
@pytest.mark.parametrize("reuse", [False, True])
def test_masks_scale_rate_and_independence_per_critic(method: str, reuse: bool) -> None:
    sampler = MaskSampler(0.1, method, reuse=reuse)
    previous = None
    for _ in range(3):  # a reused buffer rewrites the old dropped positions correctly
        mask = sampler.draw((2, 512, 256), th.device("cpu")).clone()
        values = mask.unique()
        assert len(values) == 2 and values[0] == 0.0 and values[1] == pytest.approx(1 / 0.9)
        kept = mask != 0
        assert abs(kept.float().mean().item() - 0.9) < 0.005
        # critic 0 and critic 1 see different masks with the right overlap: P(both dropped) = p^2
        both = (~kept[0] & ~kept[1]).float().mean().item()
        assert abs(both - 0.01) < 0.002
        if previous is not None:  # consecutive draws are independent too
            assert abs((~kept & ~previous).float().mean().item() - 0.01) < 0.002
        previous = kept


def test_critic_masks_follow_the_modes_and_change_every_forward() -> None:
    from sb3_speq import SPEQ

    model = SPEQ("MlpPolicy", "Pendulum-v1", policy_kwargs={"dropout_rate": 0.2, "net_arch": [64]}, seed=0)
    critic = model.critic
    critic.set_training_mode(True)
    first, second = critic.dropout_masks(32), critic.dropout_masks(32)
    assert first is not None and second is not None and not th.equal(first[0], second[0])
    x = th.randn(32, 4)
    assert not th.equal(critic.q_values(x), critic.q_values(x))
    critic.set_training_mode(False)
    assert critic.dropout_masks(32) is None and th.equal(critic.q_values(x), critic.q_values(x))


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
