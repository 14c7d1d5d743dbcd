"""The pieces of SAC's critic update that the online update, the reference phase and the fast phase share."""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch as th

#: SB3's ``SquashedDiagGaussianDistribution`` epsilon in the tanh log-det correction
TANH_EPS = 1e-6


class NonFiniteLossError(RuntimeError):
    """A critic loss (or the held-out validation metric) became NaN or infinite; training stopped before stepping on it."""


class NonFiniteLoss(Exception):
    """
    A loss is NaN or infinite (raised before any optimizer step on it), its message saying which and where
    (``"critic loss is nan at update 3 of 600"``); ``train()`` and ``stabilize()`` raise it to the user as
    :class:`NonFiniteLossError`, with where in training.
    """


def critic_step(
    loss: th.Tensor,
    optimizer: th.optim.Optimizer,
    params: Iterable[th.Tensor],
    target_params: Iterable[th.Tensor] | None,
    tau: float,
    check_finite: bool = True,
) -> float:
    """
    The critics' optimizer step on ``loss`` and, unless ``target_params`` is ``None``, the targets' soft update
    ``theta' <- (1 - tau) theta' + tau theta``: online training and both phase paths take this step.

    :param check_finite: read the loss and raise :class:`NonFiniteLoss` before stepping if it is not finite
    :return: the loss's value if it was read, else NaN
    """
    value = loss.item() if check_finite else math.nan
    if check_finite and not math.isfinite(value):
        raise NonFiniteLoss(f"critic loss is {value}")
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    if target_params is not None:
        with th.no_grad():
            for target, param in zip(target_params, params):
                target.lerp_(param, tau)
    return value


def target_subset(n_critics: int, n_target: int | None, device: th.device) -> th.Tensor | None:
    """RedQ's in-target minimisation: a random ``n_target`` of the target critics (``None``: all)."""
    if n_target is None or n_target >= n_critics:
        return None
    return th.randperm(n_critics, device=device)[:n_target]


def critic_loss(current_q: th.Tensor, target_q: th.Tensor) -> th.Tensor:
    """
    Half the mean squared TD error of ``(n_critics, batch, 1)`` Q-values against ``(batch, 1)`` targets,
    summed over critics (SB3 SAC's and the authors' loss); every path looks it up here when it runs.
    """
    return 0.5 * (current_q - target_q).pow(2).mean(dim=(1, 2)).sum()


def squashed_sample(
    mean: th.Tensor, std: th.Tensor, log_density_const: th.Tensor, noise: th.Tensor
) -> tuple[th.Tensor, th.Tensor]:
    """``tanh(mean + std * noise)`` and its log-density, as SB3 computes them; ``log_density_const``: see FastStabilization."""
    actions = th.tanh(mean + std * noise)
    log_prob = (
        log_density_const
        - 0.5 * noise.pow(2).sum(dim=1, keepdim=True)
        - th.log(1 - actions.pow(2) + TANH_EPS).sum(dim=1, keepdim=True)
    )
    return actions, log_prob


def td_target(
    rewards: th.Tensor,
    discounts: th.Tensor,
    next_q: th.Tensor,
    next_log_prob: th.Tensor,
    ent_coef: th.Tensor,
    subset: th.Tensor | None,
) -> th.Tensor:
    """
    The soft TD target ``r + gamma (1 - d) (min_i Q'_i(s', a') - alpha log pi(a'|s'))``, ``(batch, 1)``, from
    ``(n_critics, batch, 1)`` target Q-values; ``subset``: the critics to take the minimum over (``None``: all).
    """
    if subset is not None:
        next_q = next_q.index_select(0, subset)
    return rewards + discounts * (next_q.min(dim=0).values - ent_coef * next_log_prob)
