"""
Every hidden layer, critic and forward pass draws its own dropout mask, on every path: the fast paths' losses
equal the reference update's in distribution (a shared mask between equal-width layers biased them).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from sb3_speq import SPEQ
from sb3_speq.common.dropout import MaskSampler
from sb3_speq.speq.losses import FastStabilization, RowCriticLoss

#: draws per side of each comparison; with one mask shared by equal-width layers these cases
#: gave z of 7.6 to 12.3
DRAWS = 1_500


def filled(net_arch: list[int], p: float, vec_normalize: bool = False) -> SPEQ:
    """A SPEQ model with a few hundred transitions and some online updates, in the modes of an update."""
    env = make_vec_env("Pendulum-v1", seed=0)
    model = SPEQ(
        "MlpPolicy",
        VecNormalize(env) if vec_normalize else env,
        learning_starts=300,
        batch_size=256,
        stabilization_freq=0,
        policy_kwargs={"net_arch": net_arch, "dropout_rate": p},
        seed=0,
    )
    model.learn(800)
    model.policy.set_training_mode(True)
    model.critic_target.set_training_mode(True)
    return model


def welch_z(a: list[float], b: list[float]) -> float:
    x, y = np.asarray(a), np.asarray(b)
    return float((x.mean() - y.mean()) / np.sqrt(x.var(ddof=1) / len(x) + y.var(ddof=1) / len(y)))


@pytest.mark.parametrize("reuse", [False, True])
@pytest.mark.parametrize("method", ["sparse", "torch"])
def test_each_layer_draws_its_own_mask(method: str, reuse: bool) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [256, 256, 256], "dropout_rate": 0.1}, seed=0)
    critic = model.critic
    critic.set_training_mode(True)
    sampler = MaskSampler(0.1, method, reuse=reuse)
    for _ in range(3):  # a sampler that reuses buffers keeps them apart draw after draw
        masks = critic.dropout_masks(256, sampler=sampler)
        assert masks is not None and len(masks) == 3
        assert len({id(m) for m in masks}) == 3 and len({m.data_ptr() for m in masks}) == 3
        dropped = [m == 0 for m in masks]
        for i in range(3):
            for j in range(i):
                assert not th.equal(dropped[i], dropped[j])
                # independent layers: P(a unit dropped in both) = p^2, not p
                assert abs((dropped[i] & dropped[j]).float().mean().item() - 0.01) < 0.003


def test_the_fast_loss_draws_separate_masks_for_online_and_target_layers() -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", policy_kwargs={"dropout_rate": 0.1}, seed=0)
    model.policy.set_training_mode(True)
    model.critic_target.set_training_mode(True)
    loss = RowCriticLoss(model.policy, model.n_target_critics)
    masks = loss.critic.dropout_masks(256, sampler=loss.sampler)
    target_masks = loss.critic_target.dropout_masks(256, sampler=loss.target_sampler)
    assert masks is not None and target_masks is not None
    pointers = {m.data_ptr() for m in [*masks, *target_masks]}
    assert len(pointers) == 4


@pytest.mark.parametrize(("net_arch", "p"), [([256, 256], 0.1), ([256, 256], 0.01), ([64, 64], 0.1)])
def test_fast_phase_loss_matches_the_reference_update_in_distribution(net_arch: list[int], p: float) -> None:
    """The mean critic loss on the same buffer rows: the fast phase's against the reference update's."""
    model = filled(net_arch, p)
    fast = FastStabilization(model, model.phase_settings(1))
    np.random.seed(0)
    indices = fast.sample_indices()
    rows = fast.table.index_select(0, indices)
    replay_data = model.replay_buffer._get_samples(indices.numpy())  # type: ignore[union-attr]
    with th.no_grad():
        reference = [model._critic_loss(replay_data).item() for _ in range(DRAWS)]
        phase = [fast.loss(rows, fast.widths, fast.ent_coef).item() for _ in range(DRAWS)]
    assert abs(welch_z(phase, reference)) < 3


@pytest.mark.parametrize(("net_arch", "vec_normalize", "compile"), [([64, 64], True, False), ([256, 256], False, True)])
def test_compiled_online_loss_matches_the_eager_online_loss_in_distribution(
    net_arch: list[int], vec_normalize: bool, compile: bool
) -> None:
    """``online_compile``'s loss on one sampled batch (normalised by VecNormalize too) against SB3's eager one."""
    model = filled(net_arch, 0.1, vec_normalize=vec_normalize)
    row_loss = RowCriticLoss(model.policy, model.n_target_critics, compile=compile)
    np.random.seed(0)
    replay_data = model.replay_buffer.sample(256, env=model._vec_normalize_env)  # type: ignore[union-attr]
    with th.no_grad():
        reference = [model._critic_loss(replay_data).item() for _ in range(DRAWS)]
        online = [model._critic_loss(replay_data, row_loss).item() for _ in range(DRAWS)]
    assert row_loss.compiled == compile
    assert abs(welch_z(online, reference)) < 3
