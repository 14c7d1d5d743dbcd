"""What a phase updates, and the fast path against the reference update."""

from __future__ import annotations

import copy
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch as th

from sb3_speq import SPEQ, NonFiniteLossError
from sb3_speq.common import phase
from sb3_speq.speq import losses
from tests.conftest import tiny_kwargs


def trained(**overrides: object) -> SPEQ:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(stabilization_freq=0, **overrides))
    model.learn(300)
    return model


def snapshot(module: th.nn.Module) -> list[th.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def changed(before: list[th.Tensor], module: th.nn.Module) -> bool:
    return any(not th.equal(a, b) for a, b in zip(before, module.parameters()))


@pytest.mark.parametrize("impl", ["fast", "reference"])
def test_phase_updates_critics_only(impl: str) -> None:
    model = trained(stabilization_impl=impl)
    actor, critic, target = snapshot(model.actor), snapshot(model.critic), snapshot(model.critic_target)
    log_ent_coef = model.log_ent_coef.detach().clone()
    actor_state = {k: v.clone() for k, v in model.actor.optimizer.state_dict()["state"][0].items()}
    steps_before = model.critic.optimizer.state_dict()["state"][0]["step"].item()
    online, actor_updates = model.critic_updates_online, model.actor_updates

    stats = model.stabilize(25)

    assert not changed(actor, model.actor)
    assert th.equal(log_ent_coef, model.log_ent_coef.detach())
    for key, value in model.actor.optimizer.state_dict()["state"][0].items():
        assert th.equal(value, actor_state[key])
    assert changed(critic, model.critic)
    assert changed(target, model.critic_target)
    # the critics' Adam state is the online one, carried on
    assert model.critic.optimizer.state_dict()["state"][0]["step"].item() == steps_before + 25
    assert (model.critic_updates_online, model.actor_updates) == (online, actor_updates)
    assert model.critic_updates_stabilization == 25
    assert model.n_stabilization_phases == 1
    assert stats["updates"] == 25 and np.isfinite(stats["critic_loss_end"])


def test_targets_are_polyak_averages_of_the_critics() -> None:
    model = trained(tau=1.0)
    model.stabilize(1)
    for online, target in zip(model.critic.parameters(), model.critic_target.parameters()):
        th.testing.assert_close(online, target)


def same_start(model: SPEQ) -> Callable[[], None]:
    """A function that puts the model's networks and optimizers back to their state now."""
    policy = copy.deepcopy(model.policy.state_dict())
    optimizers = [(opt, copy.deepcopy(opt.state_dict())) for opt in (model.critic.optimizer, model.actor.optimizer)]

    def restore() -> None:
        model.policy.load_state_dict(policy)
        for opt, state in optimizers:
            # a copy each time: load_state_dict keeps the given tensors, which the next steps change
            opt.load_state_dict(copy.deepcopy(state))

    return restore


def test_fast_path_matches_reference_without_dropout() -> None:
    # Same state, seed and buffer: the two implementations draw the same batches and the same noise.
    model = trained(policy_kwargs={"net_arch": [32, 32], "dropout_rate": 0.0})
    restore = same_start(model)
    results = []
    for impl in ("reference", "fast"):
        restore()
        model.stabilization_impl = impl
        np.random.seed(123)
        th.manual_seed(123)
        stats = model.stabilize(300)
        results.append((stats, snapshot(model.critic), snapshot(model.critic_target)))
    (ref_stats, ref_critic, ref_target), (fast_stats, fast_critic, fast_target) = results
    assert fast_stats["critic_loss_start"] == pytest.approx(ref_stats["critic_loss_start"], rel=1e-5)
    assert fast_stats["critic_loss_end"] == pytest.approx(ref_stats["critic_loss_end"], rel=1e-3)
    for a, b in zip(ref_critic + ref_target, fast_critic + fast_target):
        th.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)


def test_fast_path_matches_reference_with_several_envs() -> None:
    from stable_baselines3.common.env_util import make_vec_env

    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    model = SPEQ(
        "MlpPolicy", env, **tiny_kwargs(stabilization_freq=0, policy_kwargs={"net_arch": [32, 32], "dropout_rate": 0.0})
    )
    model.learn(200)
    restore = same_start(model)
    losses = []
    for impl in ("reference", "fast"):
        restore()
        model.stabilization_impl = impl
        np.random.seed(7)
        th.manual_seed(7)
        losses.append(model.stabilize(50)["critic_loss_end"])
    assert losses[1] == pytest.approx(losses[0], rel=1e-3)


@pytest.mark.parametrize("impl", ["fast", "reference"])
def test_online_targets_are_polyak_averages(impl: str) -> None:
    model = trained(tau=0.3, stabilization_impl=impl)
    target_before = snapshot(model.critic_target)
    model.train(gradient_steps=1, batch_size=model.batch_size)
    for old, critic, target in zip(target_before, model.critic.parameters(), model.critic_target.parameters()):
        th.testing.assert_close(target, 0.7 * old + 0.3 * critic)


def test_dropout_active_in_target_by_default_and_off_on_request() -> None:
    x = th.randn(64, 4)
    model = trained(policy_kwargs={"net_arch": [32, 32], "dropout_rate": 0.5})
    assert model.critic_target.training
    with th.no_grad():
        assert not th.equal(model.critic_target.q_values(x), model.critic_target.q_values(x))
    model = trained(policy_kwargs={"net_arch": [32, 32], "dropout_rate": 0.5, "target_dropout": False})
    model.stabilize(2)
    assert not model.critic_target.training
    with th.no_grad():
        assert th.equal(model.critic_target.q_values(x), model.critic_target.q_values(x))


@pytest.mark.parametrize("impl", ["fast", "reference"])
def test_non_finite_loss_stops_training_and_names_phase_and_update(impl: str) -> None:
    model = trained(stabilization_impl=impl)
    model.stabilize(3)
    with th.no_grad():
        model.replay_buffer.rewards[5:10] = np.inf  # type: ignore[union-attr]
    model.batch_size = model.replay_buffer.size()  # every batch now holds an infinite reward
    before = snapshot(model.critic)
    with pytest.raises(NonFiniteLossError, match=r"at update 1 of 10 in stabilization phase 2"):
        model.stabilize(10)
    assert not changed(before, model.critic)  # nothing was trained on the bad loss


def test_stabilize_needs_data() -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs())
    with pytest.raises(RuntimeError, match="non-empty replay buffer"):
        model.stabilize(10)


def test_stabilize_on_a_loaded_model_without_learn(tmp_path: Path) -> None:
    path, buffer = _trained(tmp_path)
    model = SPEQ.load(path)
    model.load_replay_buffer(buffer)
    phases, updates = model.n_stabilization_phases, model.critic_updates_stabilization
    stats = model.stabilize(10)
    assert stats["updates"] == 10
    assert model.n_stabilization_phases == phases + 1
    assert model.critic_updates_stabilization == updates + 10


@pytest.mark.parametrize("impl", ["fast", "reference"])
def test_interrupted_phase_counts_every_applied_update(impl: str, monkeypatch: pytest.MonkeyPatch) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(stabilization_freq=0, stabilization_impl=impl))
    model.learn(100)
    before = model.critic_updates_stabilization, model.total_gradient_steps
    calls = []
    target = (losses.FastStabilization, "update") if impl == "fast" else (phase, "reference_update")
    original = getattr(*target)

    def interrupted(*args, **kwargs):  # type: ignore[no-untyped-def]
        if len(calls) == 777:
            raise KeyboardInterrupt
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(*target, interrupted)
    with pytest.raises(KeyboardInterrupt):
        model.stabilize(1_000)
    assert model.critic_updates_stabilization == before[0] + 777
    assert model.total_gradient_steps == before[1] + 2 * 777
    assert model.n_stabilization_phases == 0  # an interrupted phase is not a finished one
    assert _owns_storage(model)


def test_failed_phase_setup_leaves_the_model_as_it_was(monkeypatch: pytest.MonkeyPatch) -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(stabilization_freq=0))
    model.learn(100)
    state = {k: v.clone() for k, v in model.policy.state_dict().items()}
    monkeypatch.setitem(sys.modules, "tqdm.rich", None)  # as if rich were not installed
    with pytest.raises(ImportError):
        model.stabilize(20, progress_bar=True)
    assert _owns_storage(model)
    assert all(th.equal(state[k], v) for k, v in model.policy.state_dict().items())
    assert model.n_stabilization_phases == 0 and model.critic_updates_stabilization == 0
    monkeypatch.undo()
    model.learn(100, reset_num_timesteps=False)  # and it trains on


def test_stabilize_zero_is_not_a_phase() -> None:
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(stabilization_freq=0))
    model.learn(60)
    stats = model.stabilize(0)
    assert stats["updates"] == 0
    assert model.n_stabilization_phases == 0 and model.critic_updates_stabilization == 0


def _trained(tmp_path: Path) -> tuple[Path, Path]:
    model = SPEQ(
        "MlpPolicy", "Pendulum-v1", **tiny_kwargs(learning_starts=100, stabilization_freq=200, stabilization_steps=50)
    )
    model.learn(300)
    model.save(tmp_path / "a")
    model.save_replay_buffer(tmp_path / "rb")
    return tmp_path / "a.zip", tmp_path / "rb.pkl"


def _owns_storage(model: SPEQ) -> bool:
    """Every critic and target parameter in its own storage (no view into a shared stack)."""
    pointers = [p.untyped_storage().data_ptr() for m in (model.critic, model.critic_target) for p in m.parameters()]
    return len(set(pointers)) == len(pointers) and all(
        p.data._base is None for m in (model.critic, model.critic_target) for p in m.parameters()
    )
