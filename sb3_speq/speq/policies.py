"""SPEQ policies: SAC's actor with an ensemble of dropout + LayerNorm critics."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import get_action_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor, FlattenExtractor, NatureCNN
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.sac.policies import SACPolicy
from torch import nn
from torch.nn import functional as F

from sb3_speq.common.checks import check_choice, check_number
from sb3_speq.common.dropout import MaskSampler

DROPOUT_METHODS = ("auto", "sparse", "torch")
#: ``nn.LayerNorm``'s default epsilon
_LN_EPS = 1e-5


def ensemble_forward(
    h: th.Tensor,
    weights: Sequence[th.Tensor],
    biases: Sequence[th.Tensor],
    ln_weights: Sequence[th.Tensor],
    ln_biases: Sequence[th.Tensor],
    masks: Sequence[th.Tensor] | None = None,
    activation: Callable[[th.Tensor], th.Tensor] = F.relu,
) -> th.Tensor:
    """
    The one definition of the critics' forward pass (the module's and the phase's): each hidden layer ``Linear ->
    Dropout -> LayerNorm -> activation`` (DroQ), then ``Linear``, all ``n`` critics in one batched matmul per layer.

    :param h: ``(n, batch, in)`` input of each critic
    :param weights: per layer ``(n, in, out)``; ``biases``, ``ln_weights``, ``ln_biases`` (empty: no LayerNorm) ``(n, 1, out)``
    :param masks: per hidden layer, ``(n, batch, out)`` inverted-dropout masks (``None``: no dropout)
    :return: ``(n, batch, 1)`` Q-values
    """
    for idx in range(len(weights) - 1):
        # bias added on its own (not baddbmm): compiled, the add fuses into the dropout/LayerNorm
        # kernel after it instead of a broadcast copy of the bias before the matmul (3-6% faster)
        h = th.bmm(h, weights[idx]) + biases[idx]
        if masks is not None:
            h = h * masks[idx]
        if ln_weights:
            h = th.addcmul(ln_biases[idx], F.layer_norm(h, h.shape[-1:], eps=_LN_EPS), ln_weights[idx])
        h = activation(h)
    return th.baddbmm(biases[-1], h, weights[-1])


class DropoutEnsembleCritic(BaseModel):
    """
    ``n_critics`` dropout + LayerNorm Q-networks (DroQ; SPEQ's critics) stacked in one tensor per layer and run
    by :func:`ensemble_forward`; SB3's ``ContinuousCritic`` interface and parameters, plus :class:`SPEQPolicy`'s.
    """

    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 2,
        share_features_extractor: bool = True,
        dropout_rate: float = 0.01,
        layer_norm: bool = True,
        dropout_method: str = "auto",
    ):
        super().__init__(
            observation_space, action_space, features_extractor=features_extractor, normalize_images=normalize_images
        )
        self.share_features_extractor = share_features_extractor
        self.n_critics = n_critics
        self.dropout_rate = dropout_rate
        self.layer_norm = layer_norm
        self.dropout_method = dropout_method
        self.activation = activation_fn()
        self._sampler = MaskSampler(dropout_rate, dropout_method)  # randomness, not state: never saved
        sizes = [features_dim + get_action_dim(action_space), *net_arch, 1]
        self.weights, self.biases, self.ln_weights, self.ln_biases = (nn.ParameterList() for _ in range(4))
        for idx, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):
            # nn.Linear's default initialisation, drawn independently for each critic
            bound = 1.0 / math.sqrt(n_in)
            self.weights.append(nn.Parameter(th.empty(n_critics, n_in, n_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(th.empty(n_critics, 1, n_out).uniform_(-bound, bound)))
            if layer_norm and idx < len(sizes) - 2:
                self.ln_weights.append(nn.Parameter(th.ones(n_critics, 1, n_out)))
                self.ln_biases.append(nn.Parameter(th.zeros(n_critics, 1, n_out)))

    def dropout_masks(self, batch: int, sampler: MaskSampler | None = None) -> list[th.Tensor] | None:
        """New masks for a forward pass, ``(n_critics, batch, width)`` per hidden layer (``None``: eval mode or dropout 0)."""
        if not self.training or self.dropout_rate == 0.0:
            return None
        if sampler is None:
            if (self._sampler.p, self._sampler.method) != (self.dropout_rate, self.dropout_method):
                self._sampler = MaskSampler(self.dropout_rate, self.dropout_method)
            sampler = self._sampler
        weight = self.weights[0]
        # one slot per layer: each hidden layer draws its own mask, also from a sampler that reuses buffers
        shapes = [(self.n_critics, batch, w.shape[-1]) for w in self.weights[:-1]]
        return [sampler.draw(shape, weight.device, weight.dtype, slot=idx) for idx, shape in enumerate(shapes)]

    def q_values(self, qvalue_input: th.Tensor) -> th.Tensor:
        """``(n_critics, batch, 1)`` Q-values of ``(batch, features + actions)`` inputs, with fresh masks in training mode."""
        h = qvalue_input.unsqueeze(0).expand(self.n_critics, -1, -1)
        masks = self.dropout_masks(h.shape[1])
        params = (list(self.weights), list(self.biases), list(self.ln_weights), list(self.ln_biases))
        return ensemble_forward(h, *params, masks=masks, activation=self.activation)

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        # a features extractor shared with the actor learns from the policy loss only (as SB3)
        with th.set_grad_enabled(not self.share_features_extractor):
            features = self.extract_features(obs, self.features_extractor)
        return tuple(self.q_values(th.cat([features, actions], dim=1)).unbind(0))

    def q1_forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """Q-value of the first network only (as SB3's ``ContinuousCritic.q1_forward``)."""
        return self(obs, actions)[0]


class SPEQPolicy(SACPolicy):
    """
    Policy class for SPEQ: SAC's tanh-Gaussian actor and an ensemble of dropout critics. Takes every
    parameter of SB3's ``SACPolicy`` (Adam and AdamW are made ``fused`` unless ``optimizer_kwargs``
    says otherwise) plus:

    :param dropout_rate: dropout probability in every hidden layer of every critic (0: no dropout)
    :param layer_norm: LayerNorm after dropout in every critic hidden layer
    :param target_dropout: keep dropout on in the target critics, as the authors' code and DroQ do
        (``False``: SB3's eval-mode target)
    :param dropout_method: how masks are sampled: ``"auto"``, ``"sparse"`` or ``"torch"`` (same
        distribution, different speed; see :mod:`sb3_speq.common.dropout`)
    """

    critic: DropoutEnsembleCritic  # type: ignore[assignment]
    critic_target: DropoutEnsembleCritic  # type: ignore[assignment]

    #: the features extractor when ``features_extractor_class`` is not given
    default_features_extractor: type[BaseFeaturesExtractor] = FlattenExtractor

    def __init__(
        self,
        *args: Any,
        dropout_rate: float = 0.01,
        layer_norm: bool = True,
        target_dropout: bool = True,
        dropout_method: str = "auto",
        **kwargs: Any,
    ):
        check_number("policy_kwargs['dropout_rate']", dropout_rate, 0.0, 1.0, open_high=True)
        check_choice("policy_kwargs['dropout_method']", dropout_method, DROPOUT_METHODS)
        check_number("policy_kwargs['n_critics']", kwargs.get("n_critics", 2), 1, integer=True)
        self.dropout_rate = dropout_rate
        self.layer_norm = layer_norm
        self.target_dropout = target_dropout
        self.dropout_method = dropout_method
        kwargs.setdefault("features_extractor_class", self.default_features_extractor)
        kwargs["optimizer_kwargs"] = optimizer_kwargs = dict(kwargs.get("optimizer_kwargs") or {})
        optimizer_class = kwargs.get("optimizer_class", th.optim.Adam)
        if optimizer_class in (th.optim.Adam, th.optim.AdamW) and not {"fused", "foreach"} & optimizer_kwargs.keys():
            optimizer_kwargs["fused"] = True  # the same update in one kernel (docs/performance.md)
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        # SACPolicy puts the target in eval mode; SPEQ's TD targets are computed with dropout on.
        self.critic_target.set_training_mode(self.target_dropout)

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> DropoutEnsembleCritic:  # type: ignore[override]
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        critic_kwargs.update(dropout_rate=self.dropout_rate, layer_norm=self.layer_norm, dropout_method=self.dropout_method)
        return DropoutEnsembleCritic(**critic_kwargs).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        names = ("dropout_rate", "layer_norm", "target_dropout", "dropout_method")
        return {**data, **{name: getattr(self, name) for name in names}}


MlpPolicy = SPEQPolicy


class CnnPolicy(SPEQPolicy):
    """:class:`SPEQPolicy` for images: ``NatureCNN`` by default (phases then take the reference path)."""

    default_features_extractor = NatureCNN


class MultiInputPolicy(SPEQPolicy):
    """:class:`SPEQPolicy` for ``Dict`` observation spaces: ``CombinedExtractor`` by default."""

    default_features_extractor = CombinedExtractor
