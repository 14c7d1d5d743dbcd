"""
The modes of the actor, the critics and the target critics online, in a phase, after a phase and after a failed
one. The target critics keep ``policy_kwargs["target_dropout"]`` as their mode throughout (SB3 keeps its target in
eval mode; SPEQ's TD targets are computed with dropout on, as the authors' code and DroQ do).
"""

from __future__ import annotations

import numpy as np
import pytest

from sb3_speq import SPEQ, NonFiniteLossError
from sb3_speq.common import phase
from sb3_speq.speq import losses
from tests.conftest import tiny_kwargs

Modes = tuple[bool, bool, bool]


def modes(model: SPEQ) -> Modes:
    return model.actor.training, model.critic.training, model.critic_target.training


def record_modes(model: SPEQ, monkeypatch: pytest.MonkeyPatch, impl: str) -> list[Modes]:
    """The modes at each phase update of the ``impl`` path (online updates go through ``_critic_loss``)."""
    seen: list[Modes] = []
    if impl == "fast":
        update = losses.FastStabilization.update

        def fast_update(self: losses.FastStabilization, *args: object, **kwargs: object) -> object:
            seen.append(modes(model))
            return update(self, *args, **kwargs)  # type: ignore[arg-type]

        monkeypatch.setattr(losses.FastStabilization, "update", fast_update)
    else:
        reference = phase.reference_update

        def reference_update(*args: object, **kwargs: object) -> object:
            seen.append(modes(model))
            return reference(*args, **kwargs)  # type: ignore[arg-type]

        monkeypatch.setattr(phase, "reference_update", reference_update)
    return seen


def record_critic_loss_modes(model: SPEQ) -> list[Modes]:
    """The modes at each critic loss SPEQ computes itself (online, and in the reference phase)."""
    seen: list[Modes] = []
    critic_loss = model._critic_loss

    def recording(*args, **kwargs):  # type: ignore[no-untyped-def]
        seen.append(modes(model))
        return critic_loss(*args, **kwargs)

    model._critic_loss = recording  # type: ignore[method-assign]
    return seen


@pytest.mark.parametrize("target_dropout", [True, False])
def test_online_updates_train_the_actor_and_the_critics(target_dropout: bool) -> None:
    model = SPEQ(
        "MlpPolicy", "Pendulum-v1", **tiny_kwargs(stabilization_freq=0, policy_kwargs={"target_dropout": target_dropout})
    )
    seen = record_critic_loss_modes(model)
    model.learn(100)
    assert seen and set(seen) == {(True, True, target_dropout)}
    assert modes(model) == (True, True, target_dropout)  # as SB3's SAC leaves them after train()
    model.predict(model.observation_space.sample())  # predict switches to eval mode, like SB3
    assert modes(model) == (False, False, target_dropout)


@pytest.mark.parametrize("impl", ["fast", "reference"])
@pytest.mark.parametrize("target_dropout", [True, False])
def test_a_phase_trains_the_critics_only_then_leaves_eval_mode(
    impl: str, target_dropout: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    kwargs = tiny_kwargs(stabilization_freq=0, stabilization_impl=impl, policy_kwargs={"target_dropout": target_dropout})
    model = SPEQ("MlpPolicy", "Pendulum-v1", **kwargs)
    model.learn(100)
    seen = record_modes(model, monkeypatch, impl)
    model.stabilize(20)
    assert len(seen) == 20 and set(seen) == {(False, True, target_dropout)}
    assert modes(model) == (False, False, target_dropout)


def test_an_actor_ablation_phase_trains_the_actor() -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(stabilization_freq=0, stabilization_updates="critic_actor"))
    model.learn(100)
    seen = record_critic_loss_modes(model)
    model.stabilize(5)
    assert set(seen) == {(True, True, True)}
    assert modes(model) == (False, False, True)


@pytest.mark.parametrize("impl", ["fast", "reference"])
def test_a_failed_phase_leaves_eval_mode_and_counts_what_it_applied(impl: str) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(stabilization_freq=0, stabilization_impl=impl))
    model.learn(100)
    assert model.replay_buffer is not None
    model.replay_buffer.rewards[:] = np.nan  # every TD target is NaN
    before = model.critic_updates_stabilization
    with pytest.raises(
        NonFiniteLossError, match=r"critic loss is nan at update 1 of 20 in stabilization phase 1; training stopped"
    ):
        model.stabilize(20)
    assert modes(model) == (False, False, True)
    assert model.critic_updates_stabilization == before and model.n_stabilization_phases == 0
