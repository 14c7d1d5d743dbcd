"""The fast phase: one loss and one forward shared with online training, eager or compiled."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_speq import SPEQ
from sb3_speq.speq import losses
from tests.conftest import tiny_kwargs
from tests.test_stabilization import same_start, snapshot, trained


def huber(current_q: th.Tensor, target_q: th.Tensor) -> th.Tensor:
    return th.nn.functional.smooth_l1_loss(current_q, target_q.expand_as(current_q), reduction="none").mean(dim=(1, 2)).sum()


def test_swapping_the_loss_changes_every_path_and_they_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    """A Huber loss, set in one place, changes online training, the fast and the reference phase alike."""
    model = trained(policy_kwargs={"net_arch": [32, 32], "dropout_rate": 0.0})
    restore = same_start(model)
    runs: dict[tuple[str, str], list[th.Tensor]] = {}
    for loss_name in ("mse", "huber"):
        if loss_name == "huber":
            monkeypatch.setattr(losses, "critic_loss", huber)
        for impl in ("reference", "fast"):
            restore()
            model.stabilization_impl = impl
            np.random.seed(3)
            th.manual_seed(3)
            model.stabilize(200)
            runs[(loss_name, f"phase {impl}")] = snapshot(model.critic)
        restore()
        np.random.seed(4)
        th.manual_seed(4)
        model.train(gradient_steps=20, batch_size=model.batch_size)
        runs[(loss_name, "online")] = snapshot(model.critic)
    for path in ("phase reference", "phase fast", "online"):
        assert any(not th.equal(a, b) for a, b in zip(runs[("mse", path)], runs[("huber", path)])), path
    for loss_name in ("mse", "huber"):  # the fast phase computes what the reference phase computes
        for a, b in zip(runs[(loss_name, "phase reference")], runs[(loss_name, "phase fast")]):
            th.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)


@pytest.mark.parametrize("dropout_rate", [0.0, 0.1])
def test_compiled_phase_matches_the_eager_phase(dropout_rate: float) -> None:
    """The same function compiled: same masks (drawn outside the graph), same losses and parameters."""
    model = trained(policy_kwargs={"net_arch": [32, 32], "dropout_rate": dropout_rate})
    restore = same_start(model)
    results = []
    for compiled in (False, True):
        restore()
        model.stabilization_compile = compiled
        np.random.seed(11)
        th.manual_seed(11)
        stats = model.stabilize(1_000)  # two windows of 500 updates
        assert stats["compiled"] == float(compiled)
        results.append((stats, snapshot(model.critic) + snapshot(model.critic_target)))
    (eager_stats, eager_params), (compiled_stats, compiled_params) = results
    assert compiled_stats["critic_loss_start"] == pytest.approx(eager_stats["critic_loss_start"], rel=1e-4)
    assert compiled_stats["critic_loss_end"] == pytest.approx(eager_stats["critic_loss_end"], rel=1e-3)
    for a, b in zip(eager_params, compiled_params):
        th.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)


def test_failed_compilation_falls_back_to_eager(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object, **kwargs: object) -> th.Tensor:
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(losses, "_COMPILED", {"cpu": broken})
    monkeypatch.setattr(losses, "_COMPILE_FAILED", [])
    model = trained()
    model.stabilization_compile = True
    with pytest.warns(UserWarning, match="torch.compile of the phase update failed"):
        stats = model.stabilize(30)
    assert stats["compiled"] == 0.0 and stats["updates"] == 30 and np.isfinite(stats["critic_loss_end"])
    assert model.critic_updates_stabilization == 30


def test_target_dropout_setting_reaches_the_fast_phase(monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[tuple[bool, bool]] = []
    original = losses.phase_loss

    def recording(params, target_params, rows, noise, masks, target_masks, *rest):  # type: ignore[no-untyped-def]
        seen.append((masks is not None, target_masks is not None))
        return original(params, target_params, rows, noise, masks, target_masks, *rest)

    monkeypatch.setattr(losses, "phase_loss", recording)
    for target_dropout in (True, False):
        model = SPEQ(
            "MlpPolicy",
            "Pendulum-v1",
            **tiny_kwargs(stabilization_freq=0, stabilization_compile=False, policy_kwargs={"target_dropout": target_dropout}),
        )
        model.learn(60)
        model.stabilize(2)
    assert seen == [(True, True), (True, True), (True, False), (True, False)]


def test_no_hidden_layer_critic() -> None:
    """SB3's custom-policy test builds critics with ``net_arch=[]``: one linear layer per critic."""
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(policy_kwargs={"net_arch": []}))
    model.learn(220)
    assert model.n_stabilization_phases == 2
    assert len(model.critic.weights) == 1  # no hidden layer


def test_a_critic_activation_other_than_relu_gives_the_reference_phase() -> None:
    """The fast path's loss is written for ReLU: a Tanh critic's phase computes what the reference phase does."""
    model = trained(policy_kwargs={"net_arch": [32, 32], "dropout_rate": 0.0, "activation_fn": th.nn.Tanh})
    reason = losses.fast_path_unsupported(model.policy, model.replay_buffer, model.phase_settings(1))
    assert reason == "activation_fn=Tanh (the fast path is written for ReLU)"
    restore = same_start(model)
    results = []
    for impl in ("reference", "fast"):
        restore()
        model.stabilization_impl = impl
        np.random.seed(5)
        th.manual_seed(5)
        stats = model.stabilize(100)
        results.append((stats.critic_loss_end, snapshot(model.critic)))
    (reference_loss, reference), (fast_loss, fast) = results
    assert fast_loss == pytest.approx(reference_loss, rel=1e-4)
    for a, b in zip(reference, fast):
        th.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)


def test_compiled_online_update_computes_what_the_eager_one_does() -> None:
    """online_compile: the same critic updates (dropout 0: the same random draws), to float tolerance."""
    model = trained(policy_kwargs={"net_arch": [32, 32], "dropout_rate": 0.0})
    restore = same_start(model)
    results = []
    for compiled in (False, True):
        restore()
        model.online_compile = compiled
        model._choose_online_loss()  # as learn() does when it starts
        np.random.seed(4)
        th.manual_seed(4)
        model.train(gradient_steps=20, batch_size=model.batch_size)
        results.append(snapshot(model.critic) + snapshot(model.critic_target) + snapshot(model.actor))
    assert model._row_loss is not None and model._row_loss.compiled
    for a, b in zip(*results):
        th.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)


def test_online_compile_auto_compiles_above_utd_1_only() -> None:
    """ "auto": any UTD above 1 compiles the online loss, SPEQ's UTD 1 keeps SB3's eager loss (and its streams)."""
    utd2 = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(gradient_steps=2, policy_delay=2, stabilization_freq=0))
    utd2.learn(80)
    assert utd2._row_loss is not None and utd2._row_loss.compiled
    speq = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs())
    speq.learn(80)
    assert speq._row_loss is None
    # asked for where the row loss cannot run: eager, with a warning that says why
    kwargs = tiny_kwargs(online_compile=True, policy_kwargs={"net_arch": [8], "activation_fn": th.nn.Tanh})
    tanh = SPEQ("MlpPolicy", "Pendulum-v1", **kwargs)
    with pytest.warns(UserWarning, match=r"online_compile=True, but the online critic loss runs eager \(activation_fn=Tanh"):
        tanh.learn(60)
    assert tanh._row_loss is None
