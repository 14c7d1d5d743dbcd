"""The written-out critic update of the phase (sb3_speq.speq.fused) against autograd."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch as th
from torch.nn import functional as F

from sb3_speq import SPEQ
from sb3_speq.speq.fused import FusedCriticUpdate
from sb3_speq.speq.policies import _LN_EPS
from sb3_speq.speq.stabilization import FastStabilization
from tests.conftest import tiny_kwargs


def trained(**policy_kwargs: Any) -> SPEQ:
    kwargs = {"net_arch": [32, 32], **policy_kwargs}
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(stabilization_freq=0, policy_kwargs=kwargs))
    model.learn(300)
    model.policy.set_training_mode(True)
    model.critic_target.set_training_mode(model.policy.target_dropout)
    model.actor.set_training_mode(False)
    return model


def autograd_gradients(
    params: dict[str, list[th.Tensor]],
    masks: list[th.Tensor | None],
    n_critics: int,
    dropped_rows: int,
    rate: float,
    layer_norm: bool,
    online_input: th.Tensor,
    target_input: th.Tensor,
    td_target: Any,
) -> tuple[th.Tensor, list[th.Tensor]]:
    """Loss and online gradients, written plainly: one critic at a time, masks given."""
    weights = [w.clone().requires_grad_(True) for w in params["weights"]]
    biases = [b.clone().requires_grad_(True) for b in params["biases"]]
    ln_w = [w.clone().requires_grad_(True) for w in params["ln_weights"]]
    ln_b = [b.clone().requires_grad_(True) for b in params["ln_biases"]]
    q_values = []
    for k in range(2 * n_critics):
        h = online_input if k < n_critics else target_input
        for idx in range(len(weights) - 1):
            h = h @ weights[idx][k] + biases[idx][k]
            if k < dropped_rows:
                h = h * masks[idx][k] / (1.0 - rate)  # type: ignore[index]
            if layer_norm:
                h = F.layer_norm(h, h.shape[-1:], eps=_LN_EPS) * ln_w[idx][k] + ln_b[idx][k]
            h = th.relu(h)
        q_values.append(h @ weights[-1][k] + biases[-1][k])
    q = th.stack(q_values)
    with th.no_grad():
        target = td_target(q[n_critics:])
    loss = 0.5 * (q[:n_critics] - target).pow(2).mean(dim=(1, 2)).sum()
    grads = th.autograd.grad(loss, weights + biases + ln_w + ln_b, allow_unused=True)
    # the gradient of the online half of each stack, in the module's parameter order
    return loss.detach(), [g[:n_critics] for g in grads]


@pytest.mark.parametrize(
    "policy_kwargs",
    [
        {},
        {"dropout_rate": 0.2},
        {"dropout_rate": 0.2, "dropout_method": "torch"},
        {"dropout_rate": 0.2, "target_dropout": False},
        {"dropout_rate": 0.2, "target_dropout": False, "dropout_method": "torch"},
        {"dropout_rate": 0.2, "layer_norm": False},
        {"dropout_rate": 0.0, "n_critics": 3, "net_arch": [16, 24, 8]},
        {"dropout_rate": 0.1, "n_critics": 3, "net_arch": [16, 24, 8]},
    ],
    ids=[
        "default",
        "dropout",
        "dense-masks",
        "no-target-dropout",
        "no-target-dropout-dense",
        "no-layernorm",
        "3-critics",
        "3-critics-dropout",
    ],
)
def test_fused_gradients_equal_autograd_with_the_same_masks(policy_kwargs: dict[str, Any]) -> None:
    model = trained(**policy_kwargs)
    fast = FastStabilization(model)
    fused = fast.fused
    assert fused is not None
    c, rows = fused.n_critics, fused.dropped_rows
    before = {
        name: [t.detach().clone() for t in getattr(fused, name)] for name in ("weights", "biases", "ln_weights", "ln_biases")
    }
    # record the masks the fused update draws, as dense keep-masks of the stacked activations
    masks: list[th.Tensor | None] = []
    original_drop = fused._drop

    def recording_drop(z: th.Tensor) -> th.Tensor | None:
        dropped = original_drop(z)
        if dropped is None:
            masks.append(None)
        elif fused.sparse:
            keep = th.ones(rows, *z.shape[1:])
            keep.put_(dropped, th.zeros(dropped.numel()))
            masks.append(keep)
        else:
            masks.append(dropped.clone())
        return dropped

    calls: list[tuple[th.Tensor, th.Tensor, Any]] = []
    original_update = fused.update_eager

    def recording_update(online_input: th.Tensor, target_input: th.Tensor, td_target: Any, check: bool) -> th.Tensor:
        calls.append((online_input.clone(), target_input.clone(), td_target))
        return original_update(online_input, target_input, td_target, check)

    fused._drop = recording_drop  # type: ignore[method-assign]
    fused.update_eager = recording_update  # type: ignore[method-assign]
    fused._optimizer_step = lambda grads: None  # type: ignore[method-assign]
    loss = fast.update(fast.sample_indices())
    if rows:
        dropped_fraction = float(np.mean([1 - m.mean().item() for m in masks if m is not None]))
        assert 0.5 * fused.rate < dropped_fraction < 1.5 * fused.rate  # the rate asked for, not a no-op
    online_input, target_input, td_target = calls[0]
    ref_loss, ref_grads = autograd_gradients(
        before, masks, c, rows, fused.rate, fused.layer_norm, online_input, target_input, td_target
    )
    th.testing.assert_close(loss, ref_loss, rtol=1e-5, atol=1e-6)
    named = fused.weight_grads + fused.bias_grads + fused.ln_weight_grads + fused.ln_bias_grads
    assert len(named) == len(ref_grads)
    for got, want in zip(named, ref_grads):
        th.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)
    fast.close()


def test_fused_and_autograd_fast_paths_agree_over_a_phase() -> None:
    results = []
    for fused_on in (True, False):
        model = trained(dropout_rate=0.0)
        fast = FastStabilization(model)
        if not fused_on:
            fast.close()  # back to the autograd path of the same class
        np.random.seed(5)
        th.manual_seed(5)
        losses = [float(fast.update(fast.sample_indices())) for _ in range(200)]
        fast.close()
        results.append((losses, [p.detach().clone() for p in model.policy.parameters()]))
    (fused_losses, fused_params), (plain_losses, plain_params) = results
    np.testing.assert_allclose(fused_losses, plain_losses, rtol=1e-5)
    for a, b in zip(fused_params, plain_params):
        th.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_phase_leaves_parameters_owning_their_storage() -> None:
    model = trained()
    model.stabilize(20)
    params = list(model.critic.parameters()) + list(model.critic_target.parameters())
    pointers = [p.untyped_storage().data_ptr() for p in params]
    assert len(set(pointers)) == len(pointers)
    assert all(p.grad is None for p in model.critic.parameters())
    # online training goes on as before
    model.learn(50, reset_num_timesteps=False)


def test_fused_path_is_the_default_and_other_activations_fall_back() -> None:
    model = trained()
    fast = FastStabilization(model)
    assert isinstance(fast.fused, FusedCriticUpdate)
    fast.close()
    model = trained(activation_fn=th.nn.Tanh)
    fast = FastStabilization(model)
    assert fast.fused is None and "Tanh" in str(fast.fused_unsupported)
    assert np.isfinite(model.stabilize(10)["critic_loss_end"])


def test_fused_adam_step_equals_torch_adam() -> None:
    results = []
    for direct in (True, False):
        model = trained(dropout_rate=0.0)
        fast = FastStabilization(model)
        assert fast.fused is not None and fast.fused._adam_lists is not None
        if not direct:
            fast.fused._adam_lists = None
            fast.fused._fused_adam_lists = lambda: None  # type: ignore[method-assign]
        np.random.seed(3)
        th.manual_seed(3)
        for _ in range(20):
            fast.update(fast.sample_indices())
        fast.close()
        state = model.critic.optimizer.state_dict()["state"]
        results.append(([p.detach().clone() for p in model.critic.parameters()], state))
    (direct_params, direct_state), (step_params, step_state) = results
    for a, b in zip(direct_params, step_params):
        th.testing.assert_close(a, b, rtol=0, atol=0)
    for key in direct_state:
        for name in ("exp_avg", "exp_avg_sq", "step"):
            th.testing.assert_close(direct_state[key][name], step_state[key][name], rtol=0, atol=0)


@pytest.mark.parametrize(
    "policy_kwargs",
    [
        {"dropout_rate": 0.2},
        {"dropout_rate": 0.2, "dropout_method": "torch"},
        {"dropout_rate": 0.2, "target_dropout": False},
        {"dropout_rate": 0.2, "layer_norm": False},
    ],
    ids=["dropout", "dense-masks", "no-target-dropout", "no-layernorm"],
)
def test_pure_step_equals_the_eager_update_with_the_same_masks(policy_kwargs: dict[str, Any]) -> None:
    """critic_step (what torch.compile compiles) against the eager written-out update."""
    from sb3_speq.speq.fused import critic_step

    model = trained(**policy_kwargs)
    fast = FastStabilization(model)
    fused = fast.fused
    assert fused is not None
    stacks = [[t.detach().clone() for t in getattr(fused, n)] for n in ("weights", "biases", "ln_weights", "ln_biases")]
    masks = fused.keep_masks(model.batch_size)
    assert masks is not None
    masks = [m.clone() for m in masks]
    # a second draw reuses the buffers (resetting only the previous positions) and is a new mask
    second = fused.keep_masks(model.batch_size)
    assert second is not None and not all(th.equal(a, b) for a, b in zip(masks, second))
    for mask in second:
        dropped = 1 - mask[: fused.dropped_rows].float().mean().item()
        assert 0.1 < dropped < 0.3  # rate 0.2: the old positions were reset, the new ones dropped
        assert bool(mask[fused.dropped_rows :].all())
    masks = [m.clone() for m in second]
    # the eager update replays these masks
    replay = [(m[: fused.dropped_rows] == 0).flatten().nonzero().flatten() for m in masks]
    if not fused.sparse:
        replay = [m[: fused.dropped_rows].clone() for m in masks]
    queue = list(replay)

    def replay_drop(z: th.Tensor) -> th.Tensor:
        dropped = queue.pop(0)
        part = z[: fused.dropped_rows]
        if fused.sparse:
            part.put_(dropped, th.zeros(dropped.numel()))
        else:
            part.mul_(dropped)
        return dropped

    fused._drop = replay_drop  # type: ignore[method-assign]
    grads_seen: list[list[th.Tensor]] = []
    fused._optimizer_step = lambda grads: grads_seen.append([g.clone() for g in grads])  # type: ignore[method-assign]
    rows = fast.table.index_select(0, fast.sample_indices())
    noise = th.randn(model.batch_size, fast.action_dim)
    loss = fused.update(rows, fast.widths, noise, fast.ent_coef, None, True)
    pure_loss, pure_grads = critic_step(
        rows, noise, fast.ent_coef, None, *stacks, masks, fused.row_eps, fused.row_scale, fast.widths, fused.n_critics
    )
    th.testing.assert_close(pure_loss, loss, rtol=1e-5, atol=1e-6)
    for got, want in zip(pure_grads, grads_seen[0]):
        th.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)
    fast.close()


def test_compiled_phase_matches_the_eager_phase() -> None:
    """One compilation (a few seconds): the compiled phase computes what the eager one does."""
    results = []
    for compile_phase in (False, True):
        model = trained(dropout_rate=0.0)
        model.stabilization_compile = compile_phase
        np.random.seed(11)
        th.manual_seed(11)
        stats = model.stabilize(100)
        assert stats["compiled"] == float(compile_phase)
        results.append((stats, [p.detach().clone() for p in model.policy.parameters()]))
    (eager_stats, eager_params), (compiled_stats, compiled_params) = results
    assert compiled_stats["critic_loss_end"] == pytest.approx(eager_stats["critic_loss_end"], rel=1e-4)
    for a, b in zip(eager_params, compiled_params):
        th.testing.assert_close(a, b, rtol=1e-3, atol=1e-5)
    # with dropout (masks from the same sampler, as dense inputs): trains, stays finite
    model = trained(dropout_rate=0.1)
    model.stabilization_compile = True
    stats = model.stabilize(1_000)  # two windows of 500 updates
    assert stats["compiled"] == 1.0 and np.isfinite(stats["critic_loss_end"])
    assert stats["critic_loss_end"] < stats["critic_loss_start"]


def test_stabilization_compile_is_checked() -> None:
    with pytest.raises(ValueError, match="stabilization_compile must be True, False or 'auto', got 'yes'"):
        SPEQ("MlpPolicy", "Pendulum-v1", stabilization_compile="yes")


def test_failed_compilation_falls_back_to_eager(monkeypatch: pytest.MonkeyPatch) -> None:
    from sb3_speq.speq import fused as fused_module

    def broken(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(fused_module, "_COMPILE_FAILED", [])
    monkeypatch.setattr(fused_module, "_COMPILED", {"step": broken})
    model = trained()
    model.stabilization_compile = True
    with pytest.warns(UserWarning, match="torch.compile of the phase update failed .*no C\\+\\+ compiler"):
        stats = model.stabilize(30)
    assert stats["compiled"] == 0.0 and stats["updates"] == 30 and np.isfinite(stats["critic_loss_end"])
    assert model.critic_updates_stabilization == 30
    # later phases of the process do not try again
    stats = model.stabilize(5)
    assert stats["compiled"] == 0.0
