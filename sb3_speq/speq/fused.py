"""
One critic update of a stabilization phase with the forward and backward passes written out.

What it computes is exactly one step of :func:`sb3_speq.speq.stabilization.reference_update`
(tested to float tolerance, and against autograd with the same dropout masks): target Q-values from
the target critics at freshly sampled next actions, the online critics' Q-values, half the mean
squared TD error summed over critics, its gradient, one step of the critics' optimizer, a Polyak step
of the targets. How it gets there:

- **Online and target critics in one stack.** For the phase, each layer's online and target
  parameters live in one ``(2 n_critics, ...)`` tensor (the modules' parameters become views into it,
  so the model sees every update, and own their storage again when the phase ends). The target
  forward pass and the online forward pass are then one batched matmul, one LayerNorm and one ReLU
  per layer instead of two of each.
- **A hand-written backward pass** for ``Linear -> Dropout -> LayerNorm -> ReLU`` layers: the same
  ATen kernels autograd would call (``bmm``, ``native_layer_norm_backward``, ``threshold_backward``),
  without building a graph, into gradient buffers allocated once per phase. The first layer's input
  gradient is not computed (nothing needs it).
- **Optionally compiled** (``compile=True``): the same update written as one pure function,
  :func:`critic_step`, which ``torch.compile`` turns into a few fused C++ loops around the matmuls.
  It computes the same thing (tested against the eager path with the same masks).
- **The optimizer step as one fused kernel**: with ``torch.optim.Adam(fused=True)`` (the policy's
  default) the step calls ``torch._fused_adam_`` on lists prepared once per phase, which is what
  ``Adam.step`` does after its per-call bookkeeping; any other optimizer gets ``optimizer.step()``.

Dropout masks come from the same samplers as :class:`~sb3_speq.speq.policies.DropoutEnsembleCritic`
(geometric positions on CPU, Bernoulli masks otherwise), drawn independently for every critic, layer
and update, and the backward pass zeroes the gradient at exactly the dropped positions.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import torch as th
from torch import nn

from sb3_speq.common.dropout import SPARSE_MAX_RATE, PositionPool
from sb3_speq.speq.losses import NonFiniteLoss, squashed_sample, td_target
from sb3_speq.speq.policies import _LN_EPS, DropoutEnsembleCritic

aten = th.ops.aten

#: the compiled :func:`critic_step`, made on first use and shared by every phase of the process
_COMPILED: dict[str, Callable[..., Any]] = {}
_COMPILE_FAILED: list[str] = []


def fused_unsupported(critic: DropoutEnsembleCritic, critic_target: DropoutEnsembleCritic) -> str | None:
    """
    Why :class:`FusedCriticUpdate` cannot train these critics, or ``None`` when it can.

    :param critic: the online critics
    :param critic_target: their targets
    :return: a reason (the phase then uses the autograd fast path)
    """
    if type(critic.activation) is not nn.ReLU:
        return f"activation {type(critic.activation).__name__} (the written-out backward pass is for ReLU)"
    if critic.training is False:
        return "critics in eval mode"
    for name in ("dropout_rate", "layer_norm", "n_critics", "dropout_method"):
        if getattr(critic, name) != getattr(critic_target, name):
            return f"critic and target differ in {name}"
    if [w.shape for w in critic.weights] != [w.shape for w in critic_target.weights]:
        return "critic and target differ in shape"
    return None


def critic_step(
    rows: th.Tensor,
    noise: th.Tensor,
    ent_coef: th.Tensor,
    subset: th.Tensor | None,
    weights: list[th.Tensor],
    biases: list[th.Tensor],
    ln_weights: list[th.Tensor],
    ln_biases: list[th.Tensor],
    masks: list[th.Tensor] | None,
    row_eps: th.Tensor,
    row_scale: th.Tensor,
    widths: tuple[int, ...],
    n_critics: int,
) -> tuple[th.Tensor, list[th.Tensor]]:
    """
    Loss and online-critic gradients of one phase update, as one pure function (no autograd, no
    in-place ops), so that ``torch.compile`` can fuse everything between the matmuls.

    :param rows: ``(batch, width)`` rows of the frozen buffer (layout in
        :class:`~sb3_speq.speq.stabilization.FastStabilization`)
    :param noise: ``(batch, A)`` standard normal noise for the next actions
    :param ent_coef: alpha (a tensor, so a new value does not recompile)
    :param subset: target critics the minimum is taken over (``None``: all)
    :param weights: per layer, the ``(2 n_critics, in, out)`` stack (online critics first)
    :param biases: per layer, ``(2 n_critics, 1, out)``
    :param ln_weights: per hidden layer, ``(2 n_critics, 1, out)`` (empty without LayerNorm)
    :param ln_biases: per hidden layer, ``(2 n_critics, 1, out)``
    :param masks: per hidden layer, ``(2 n_critics, batch, out)`` keep-masks, 1 kept and 0 dropped
        (rows that do not drop are all ones; float, which the compiled loops vectorise better than
        bool), ``None`` without dropout
    :param row_eps: ``(2 n_critics, 1, 1)`` LayerNorm epsilon of each critic (``eps / scale**2``
        where units were dropped: LayerNorm absorbs the inverted-dropout scale)
    :param row_scale: ``(2 n_critics, 1, 1)`` inverted-dropout scale of each critic (used without
        LayerNorm)
    :param widths: the column widths of ``rows``
    :param n_critics: critics per half of the stack
    :return: the loss (0-dim) and the gradients in the modules' parameter order (weights, biases,
        LayerNorm weights, LayerNorm biases)
    """
    c = n_critics
    _, _, rewards, discounts, next_features, mean, std, log_density_const = rows.split(widths, dim=1)
    next_actions, next_log_prob = squashed_sample(mean, std, log_density_const, noise)
    online_input = rows[:, : widths[0] + widths[1]].expand(c, -1, -1)
    target_input = th.cat([next_features, next_actions], dim=1).expand(c, -1, -1)
    z = th.cat(
        [
            th.baddbmm(biases[0][:c], online_input, weights[0][:c]),
            th.baddbmm(biases[0][c:], target_input, weights[0][c:]),
        ]
    )
    n_hidden = len(weights) - 1
    saved: list[tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]] = []
    layer_input, h = online_input, z
    for idx in range(n_hidden):
        if idx > 0:
            z = th.baddbmm(biases[idx], h, weights[idx])
        if masks is not None:
            z = z * masks[idx]
        if ln_weights:
            centered = z - z.mean(dim=-1, keepdim=True)
            rstd = th.rsqrt(centered.pow(2).mean(dim=-1, keepdim=True) + row_eps)
            normalized = centered * rstd
            h = th.relu(normalized * ln_weights[idx] + ln_biases[idx])
        else:
            normalized = rstd = z
            h = th.relu(z * row_scale if masks is not None else z)
        saved.append((layer_input, normalized[:c], rstd[:c], h[:c]))
        layer_input = h[:c]
    q = th.baddbmm(biases[-1], h, weights[-1])
    error = q[:c] - td_target(rewards, discounts, q[c:], next_log_prob, ent_coef, subset)
    batch = rows.shape[0]
    loss = error.pow(2).sum() * (0.5 / batch)

    grad = error * (1.0 / batch)
    weight_grads: list[th.Tensor] = [grad] * len(weights)
    bias_grads: list[th.Tensor] = [grad] * len(weights)
    ln_weight_grads: list[th.Tensor] = [grad] * (n_hidden if ln_weights else 0)
    ln_bias_grads: list[th.Tensor] = [grad] * (n_hidden if ln_weights else 0)
    weight_grads[-1] = th.bmm(layer_input.transpose(1, 2), grad)
    bias_grads[-1] = grad.sum(dim=1, keepdim=True)
    grad = th.bmm(grad, weights[-1][:c].transpose(1, 2))
    for idx in reversed(range(n_hidden)):
        inputs, normalized, rstd, activation = saved[idx]
        grad = th.where(activation > 0, grad, 0.0)
        if ln_weights:
            ln_weight_grads[idx] = (grad * normalized).sum(dim=1, keepdim=True)
            ln_bias_grads[idx] = grad.sum(dim=1, keepdim=True)
            grad_normalized = grad * ln_weights[idx][:c]
            grad = rstd * (
                grad_normalized
                - grad_normalized.mean(dim=-1, keepdim=True)
                - normalized * (grad_normalized * normalized).mean(dim=-1, keepdim=True)
            )
        elif masks is not None:
            grad = grad * row_scale[:c]
        if masks is not None:
            grad = grad * masks[idx][:c]
        weight_grads[idx] = th.bmm(inputs.transpose(1, 2), grad)
        bias_grads[idx] = grad.sum(dim=1, keepdim=True)
        if idx > 0:
            grad = th.bmm(grad, weights[idx][:c].transpose(1, 2))
    return loss, weight_grads + bias_grads + ln_weight_grads + ln_bias_grads


def _raise_if_not_finite(loss: th.Tensor) -> None:
    """Raise :class:`NonFiniteLoss` when the loss is NaN or infinite (reads it on the host)."""
    value = loss.item()
    if not math.isfinite(value):
        raise NonFiniteLoss(value)


def compiled_critic_step() -> Callable[..., Any] | None:
    """:func:`critic_step` compiled with ``torch.compile`` (once per process), ``None`` if that failed."""
    if _COMPILE_FAILED:
        return None
    if "step" not in _COMPILED:
        _COMPILED["step"] = th.compile(critic_step, dynamic=False)
    return _COMPILED["step"]


class _Saved(NamedTuple):
    """What one hidden layer's backward pass needs from its forward pass (online half only)."""

    layer_input: th.Tensor
    pre_norm: th.Tensor
    normalized: th.Tensor
    mean: th.Tensor
    rstd: th.Tensor
    activation: th.Tensor
    dropped: th.Tensor | None


class FusedCriticUpdate:
    """
    Online and target critics of one phase, trained with a written-out forward and backward pass.

    Construct it at the start of a phase and call :meth:`close` at its end (the modules'
    parameters alias a shared stack in between).

    :param critic: the online critics (updated)
    :param critic_target: the target critics (Polyak-averaged towards ``critic``)
    :param optimizer: the critics' optimizer, whose state carries on from online training
    :param tau: Polyak coefficient
    :param target_dropout: whether the target critics drop units too (the policy's ``target_dropout``)
    :param compile: run :func:`critic_step` compiled with ``torch.compile`` instead of the eager
        written-out pass (falls back to eager, with a warning, if compilation fails)
    """

    def __init__(
        self,
        critic: DropoutEnsembleCritic,
        critic_target: DropoutEnsembleCritic,
        optimizer: th.optim.Optimizer,
        tau: float,
        target_dropout: bool,
        compile: bool = False,
    ):
        reason = fused_unsupported(critic, critic_target)
        if reason is not None:
            raise ValueError(f"the fused critic update does not support {reason}")
        self.critic, self.critic_target, self.optimizer, self.tau = critic, critic_target, optimizer, tau
        self.target_dropout = target_dropout
        self.n_critics = c = critic.n_critics
        self.n_hidden = critic.n_hidden
        self.layer_norm = critic.layer_norm
        self.rate = critic.dropout_rate
        self.scale = 1.0 / (1.0 - self.rate)
        # leading critics of the stack that drop units: the online ones, and the targets if asked
        self.dropped_rows = 0 if self.rate == 0.0 else (2 * c if target_dropout else c)
        device = critic.weights[0].device
        self.sparse = critic.dropout_method == "sparse" or (
            critic.dropout_method == "auto" and device.type == "cpu" and self.rate <= SPARSE_MAX_RATE
        )
        self._pools: dict[int, PositionPool] = {}
        self._zero = th.zeros((), device=device)
        self._one = th.ones((), device=device)

        self.params: list[th.Tensor] = list(critic.parameters())
        self.target_params: list[th.Tensor] = list(critic_target.parameters())
        self.weights = self._stack(critic.weights, critic_target.weights)
        self.biases = self._stack(critic.biases, critic_target.biases)
        self.ln_weights = self._stack(critic.ln_weights, critic_target.ln_weights)
        self.ln_biases = self._stack(critic.ln_biases, critic_target.ln_biases)
        # views of the stacks used every update, made once (the stacks are updated in place)
        self.first = (self.biases[0][:c], self.weights[0][:c], self.biases[0][c:], self.weights[0][c:])
        self.online_weights_t = [w[:c].transpose(1, 2) for w in self.weights]
        self.online_ln_weights = [w[:c] for w in self.ln_weights]

        self.grads = [th.zeros_like(p) for p in self.params]
        index = {id(p): i for i, p in enumerate(self.params)}
        self.weight_grads = [self.grads[index[id(p)]] for p in critic.weights]
        self.bias_grads = [self.grads[index[id(p)]] for p in critic.biases]
        self.ln_weight_grads = [self.grads[index[id(p)]] for p in critic.ln_weights]
        self.ln_bias_grads = [self.grads[index[id(p)]] for p in critic.ln_biases]
        assert [index[id(p)] for p in [*critic.weights, *critic.biases, *critic.ln_weights, *critic.ln_biases]] == list(
            range(len(self.params))
        ), "critic_step returns gradients in the modules' parameter order"
        for param, grad in zip(self.params, self.grads):
            param.grad = grad
        self._adam_lists = self._fused_adam_lists()
        self._pointers = [p.data_ptr() for p in self.params + self.target_params]

        # what the compiled step takes besides the batch: keep-masks (reused buffers) and, per
        # critic of the stack, the LayerNorm epsilon and the inverted-dropout scale
        self.compiled = compiled_critic_step() if compile else None
        self._masks: list[th.Tensor] | None = None
        self._mask_positions: list[th.Tensor | None] = []
        dropped = th.arange(2 * c, device=device).reshape(-1, 1, 1) < self.dropped_rows
        dtype = self.weights[0].dtype
        self.row_eps = th.where(dropped, _LN_EPS / self.scale**2, _LN_EPS).to(dtype)
        self.row_scale = th.where(dropped, self.scale, 1.0).to(dtype)

    def _stack(self, online: nn.ParameterList, target: nn.ParameterList) -> list[th.Tensor]:
        """One ``(2 n_critics, ...)`` tensor per layer; the parameters become views into it."""
        stacks = []
        for param, target_param in zip(online, target):
            stack = th.cat([param.detach(), target_param.detach()])
            param.data, target_param.data = stack[: self.n_critics], stack[self.n_critics :]
            stacks.append(stack)
        return stacks

    def valid_for(self, optimizer: th.optim.Optimizer, target_dropout: bool) -> bool:
        """
        Whether this update still trains the modules' parameters: they still alias the stack (moving
        the policy to another device, for one, replaces them), with the same optimizer and dropout
        settings. Kept between online updates, it is checked before each use.
        """
        return (
            optimizer is self.optimizer
            and target_dropout == self.target_dropout
            and all(p.data_ptr() == ptr for p, ptr in zip(self.params + self.target_params, self._pointers))
            and all(p.grad is g for p, g in zip(self.params, self.grads))
        )

    def refresh_optimizer_state(self) -> None:
        """Re-read the optimizer's state tensors (loading an optimizer state replaces them)."""
        self._adam_lists = self._fused_adam_lists()

    def close(self) -> None:
        """End of the phase: every parameter owns its storage again, gradients are released."""
        for param in self.params + self.target_params:
            param.data = param.data.clone()
        for param in self.params:
            param.grad = None

    def _fused_adam_lists(self) -> tuple[list[th.Tensor], list[th.Tensor], list[th.Tensor]] | None:
        """Adam state lists for ``torch._fused_adam_``, or ``None`` to call ``optimizer.step()``."""
        opt = self.optimizer
        if not isinstance(opt, th.optim.Adam) or len(opt.param_groups) != 1:
            return None
        group = opt.param_groups[0]
        if not group.get("fused") or group["amsgrad"] or group["maximize"] or group.get("differentiable"):
            return None
        if group.get("capturable") or isinstance(group["lr"], th.Tensor):
            return None
        if [id(p) for p in group["params"]] != [id(p) for p in self.params]:
            return None
        states = [opt.state.get(p) for p in self.params]
        if any(not s or "step" not in s or not isinstance(s["step"], th.Tensor) for s in states):
            return None  # no step taken yet: ``optimizer.step()`` creates the state
        return [s["exp_avg"] for s in states], [s["exp_avg_sq"] for s in states], [s["step"] for s in states]  # type: ignore[index]

    def _optimizer_step(self, grads: list[th.Tensor]) -> None:
        if self._adam_lists is None:
            if grads is not self.grads:
                for param, grad in zip(self.params, grads):
                    param.grad = grad
            self.optimizer.step()
            self._adam_lists = self._fused_adam_lists()
            return
        exp_avgs, exp_avg_sqs, steps = self._adam_lists
        group = self.optimizer.param_groups[0]
        th._foreach_add_(steps, 1)
        step = th._fused_adamw_ if group.get("decoupled_weight_decay") else th._fused_adam_
        step(
            self.params,
            grads,
            exp_avgs,
            exp_avg_sqs,
            [],
            steps,
            amsgrad=False,
            lr=group["lr"],
            beta1=group["betas"][0],
            beta2=group["betas"][1],
            weight_decay=group["weight_decay"],
            eps=group["eps"],
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )

    def _drop(self, z: th.Tensor) -> th.Tensor | None:
        """Zero units of the first ``dropped_rows`` critics of ``z`` in place; return what was dropped."""
        if self.dropped_rows == 0:
            return None
        part = z[: self.dropped_rows]
        if self.sparse:
            pool = self._pools.get(part.numel())
            if pool is None:
                pool = self._pools[part.numel()] = PositionPool(part.numel(), self.rate, z.device)
            positions = pool.next()
            part.put_(positions, self._zero.expand(positions.numel()))
            return positions
        mask = th.empty_like(part).bernoulli_(1.0 - self.rate)
        part.mul_(mask)
        return mask

    def _drop_grad(self, grad: th.Tensor, dropped: th.Tensor) -> None:
        """Zero the online critics' gradient ``grad`` where their units were dropped."""
        if self.sparse:
            online = dropped[: int(th.searchsorted(dropped, grad.numel()))] if self.dropped_rows > self.n_critics else dropped
            grad.put_(online, self._zero.expand(online.numel()))
        else:
            grad.mul_(dropped[: self.n_critics])

    def _norm(self, z: th.Tensor, idx: int) -> tuple[th.Tensor, th.Tensor, th.Tensor, th.Tensor]:
        """LayerNorm (absorbing the dropout scale where units were dropped), affine and ReLU."""
        width = [z.shape[-1]]
        if self.dropped_rows in (0, 2 * self.n_critics):
            # LayerNorm(scale * z, eps) == LayerNorm(z, eps / scale**2)
            eps = _LN_EPS if self.dropped_rows == 0 else _LN_EPS / self.scale**2
            normalized, mean, rstd = aten.native_layer_norm(z, width, None, None, eps)
        else:  # only the online half dropped units: two epsilons
            c = self.n_critics
            parts = [
                aten.native_layer_norm(z[:c], width, None, None, _LN_EPS / self.scale**2),
                aten.native_layer_norm(z[c:], width, None, None, _LN_EPS),
            ]
            normalized, mean, rstd = (th.cat([a, b]) for a, b in zip(*parts))
        activation = th.addcmul(self.ln_biases[idx], normalized, self.ln_weights[idx]).relu_()
        return normalized, mean, rstd, activation

    def keep_masks(self, batch: int) -> list[th.Tensor] | None:
        """
        Keep-masks for :func:`critic_step`, one per hidden layer, drawn anew (``None``
        without dropout). The buffers are reused: with the sparse sampler only the previous and
        the new dropped positions are written, not the whole mask.
        """
        if self.dropped_rows == 0:
            return None
        if self._masks is None or self._masks[0].shape[1] != batch:
            shape, device = (2 * self.n_critics, batch), self.weights[0].device
            dtype = self.weights[0].dtype
            self._masks = [th.ones(*shape, w.shape[-1], device=device, dtype=dtype) for w in self.weights[:-1]]
            self._mask_positions = [None] * len(self._masks)
        rows = self.dropped_rows
        for idx, mask in enumerate(self._masks):
            part = mask[:rows]
            if not self.sparse:
                part.bernoulli_(1.0 - self.rate)
                continue
            previous = self._mask_positions[idx]
            if previous is not None:
                part.put_(previous, self._one.expand(previous.numel()))
            pool = self._pools.get(part.numel())
            if pool is None:
                pool = self._pools[part.numel()] = PositionPool(part.numel(), self.rate, part.device)
            positions = self._mask_positions[idx] = pool.next()
            part.put_(positions, self._zero.expand(positions.numel()))
        return self._masks

    def update(
        self,
        rows: th.Tensor,
        widths: tuple[int, ...],
        noise: th.Tensor,
        ent_coef: th.Tensor,
        subset: th.Tensor | None,
        check_finite: bool,
    ) -> th.Tensor:
        """
        One critic update on a mini-batch of frozen-buffer rows.

        :param rows: ``(batch, width)`` rows (layout in :class:`~sb3_speq.speq.stabilization.FastStabilization`)
        :param widths: the column widths of ``rows``
        :param noise: ``(batch, A)`` standard normal noise for the next actions
        :param ent_coef: alpha
        :param subset: target critics the minimum is taken over (``None``: all)
        :param check_finite: raise :class:`NonFiniteLoss` before any parameter changes when the loss
            is not finite
        :return: the loss (0-dim tensor on the device)
        """
        if self.compiled is not None:
            args = (
                rows, noise, ent_coef, subset, self.weights, self.biases, self.ln_weights, self.ln_biases,
                self.keep_masks(rows.shape[0]), self.row_eps, self.row_scale, widths, self.n_critics,
            )  # fmt: skip
            try:
                with th.no_grad():
                    loss, grads = self.compiled(*args)
            except Exception as error:  # compiling needs a working C++ toolchain; never fail a run over it
                _COMPILE_FAILED.append(repr(error))
                warnings.warn(f"SPEQ: torch.compile of the phase update failed ({error!r}); using the eager update")
                self.compiled = None
            else:
                with th.no_grad():
                    if check_finite:
                        _raise_if_not_finite(loss)
                    self._step(grads, polyak=True)
                return loss
        _, _, rewards, discounts, next_features, mean, std, log_density_const = rows.split(widths, dim=1)
        with th.no_grad():
            next_actions, next_log_prob = squashed_sample(mean, std, log_density_const, noise)
            target_input = th.cat([next_features, next_actions], dim=1)

        def target(next_q: th.Tensor) -> th.Tensor:
            return td_target(rewards, discounts, next_q, next_log_prob, ent_coef, subset)

        return self.update_eager(rows[:, : widths[0] + widths[1]], target_input, target, check_finite)

    def _step(self, grads: list[th.Tensor], polyak: bool) -> None:
        """The optimizer step on ``grads`` and, if ``polyak``, the Polyak step of the targets."""
        self._optimizer_step(grads)
        if polyak:
            th._foreach_lerp_(self.target_params, self.params, self.tau)

    def update_eager(
        self,
        online_input: th.Tensor,
        target_input: th.Tensor,
        td_target: Callable[[th.Tensor], th.Tensor],
        check_finite: bool,
        polyak: bool = True,
    ) -> th.Tensor:
        """
        One critic update, eager.

        :param online_input: ``(batch, in)`` critic input ``[phi(s), a]``
        :param target_input: ``(batch, in)`` target critic input ``[phi(s'), a']``
        :param td_target: maps the target critics' ``(n_critics, batch, 1)`` Q-values to the
            ``(batch, 1)`` TD target
        :param check_finite: raise before any parameter changes when the loss is not finite
        :param polyak: Polyak-update the targets after the step (online, every
            ``target_update_interval`` updates; in phases, always)
        :return: the loss (0-dim tensor on the device)
        """
        c, batch = self.n_critics, online_input.shape[0]
        with th.no_grad():
            # forward, online critics [0, c) and target critics [c, 2c) of the stack together
            bias_online, weight_online, bias_target, weight_target = self.first
            z = th.empty(2 * c, batch, weight_online.shape[-1], dtype=weight_online.dtype, device=weight_online.device)
            layer_input = online_input.expand(c, -1, -1)
            th.baddbmm(bias_online, layer_input, weight_online, out=z[:c])
            th.baddbmm(bias_target, target_input.expand(c, -1, -1), weight_target, out=z[c:])
            saved: list[_Saved] = []
            h = z
            for idx in range(self.n_hidden):
                if idx > 0:
                    z = th.baddbmm(self.biases[idx], h, self.weights[idx])
                dropped = self._drop(z)
                if self.layer_norm:
                    normalized, mean, rstd, h = self._norm(z, idx)
                else:
                    if dropped is not None:
                        z[: self.dropped_rows].mul_(self.scale)
                    normalized = mean = rstd = z
                    h = th.relu(z)
                saved.append(_Saved(layer_input, z[:c], normalized[:c], mean[:c], rstd[:c], h[:c], dropped))
                layer_input = h[:c]
            q_all = th.baddbmm(self.biases[-1], h, self.weights[-1])
            error = q_all[:c] - td_target(q_all[c:])
            # half the mean squared error of each critic, summed over critics
            flat_error = error.view(-1)
            loss = th.dot(flat_error, flat_error).mul_(0.5 / batch)
            if check_finite:
                _raise_if_not_finite(loss)

            # backward, online critics only
            grad = error.mul_(1.0 / batch)
            th.bmm(layer_input.transpose(1, 2), grad, out=self.weight_grads[-1])
            th.sum(grad, 1, keepdim=True, out=self.bias_grads[-1])
            grad = th.bmm(grad, self.online_weights_t[-1])
            for idx in reversed(range(self.n_hidden)):
                s = saved[idx]
                grad = aten.threshold_backward(grad, s.activation, 0)
                if self.layer_norm:
                    th.sum(grad * s.normalized, 1, keepdim=True, out=self.ln_weight_grads[idx])
                    th.sum(grad, 1, keepdim=True, out=self.ln_bias_grads[idx])
                    grad.mul_(self.online_ln_weights[idx])
                    width = [grad.shape[-1]]
                    grad = aten.native_layer_norm_backward(
                        grad, s.pre_norm, width, s.mean, s.rstd, None, None, [True, False, False]
                    )[0]
                elif s.dropped is not None:
                    grad = grad * self.scale
                if s.dropped is not None:
                    self._drop_grad(grad, s.dropped)
                th.bmm(s.layer_input.transpose(1, 2), grad, out=self.weight_grads[idx])
                th.sum(grad, 1, keepdim=True, out=self.bias_grads[idx])
                if idx > 0:
                    grad = th.bmm(grad, self.online_weights_t[idx])

            self._step(self.grads, polyak)
        return loss
