"""``SPEQCrossQ``: sb3-contrib's CrossQ at UTD 1 plus, every F env steps, a phase of N critic-only updates."""

from __future__ import annotations

from typing import Any, TypeVar

import torch as th
from sb3_contrib import CrossQ
from sb3_contrib.crossq.policies import CrossQPolicy
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples
from torch.nn import functional as F

from sb3_speq.common.phase import PhaseSettings
from sb3_speq.common.schedule import LEARNING_STARTS, STABILIZATION_FREQ, STABILIZATION_STEPS
from sb3_speq.common.stabilization import OfflineStabilization

SelfSPEQCrossQ = TypeVar("SelfSPEQCrossQ", bound="SPEQCrossQ")


def crossq_critic_loss(policy: CrossQPolicy, replay_data: ReplayBufferSamples, gamma: float, ent_coef: th.Tensor) -> th.Tensor:
    """
    CrossQ's critic loss on a batch, as sb3-contrib's ``CrossQ.train()`` computes it: the next actions from the
    actor with its BatchRenorm in eval mode, one joint forward pass of ``(s, a)`` and ``(s', a')`` through the
    critics with their BatchRenorm in training mode (which updates its statistics), the minimum over the critics
    of the next values, detached, and half the mean squared TD error summed over the critics.

    :param policy: CrossQ's policy (its actor and critics)
    :param replay_data: a batch of the replay buffer
    :param gamma: the discount factor (n-step batches carry their own)
    :param ent_coef: the entropy coefficient alpha, detached
    :return: the critic loss
    """
    actor, critic = policy.actor, policy.critic
    discounts = replay_data.discounts if replay_data.discounts is not None else gamma
    with th.no_grad():
        actor.set_bn_training_mode(False)
        next_actions, next_log_prob = actor.action_log_prob(replay_data.next_observations)
    all_obs = th.cat([replay_data.observations, replay_data.next_observations], dim=0)
    all_actions = th.cat([replay_data.actions, next_actions], dim=0)
    critic.set_bn_training_mode(True)
    all_q_values = th.cat(critic(all_obs, all_actions), dim=1)
    critic.set_bn_training_mode(False)
    current_q_values, next_q_values = th.split(all_q_values, len(replay_data.rewards), dim=0)
    with th.no_grad():
        next_q = next_q_values.detach().min(dim=1, keepdim=True).values - ent_coef * next_log_prob.reshape(-1, 1)
        target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q
    loss = 0.5 * sum(F.mse_loss(current_q, target_q_values) for current_q in current_q_values.T[..., None])
    assert isinstance(loss, th.Tensor)
    return loss


class SPEQCrossQ(OfflineStabilization, CrossQ):
    """
    sb3-contrib's CrossQ (BatchRenorm critics, no target networks, UTD 1) with SPEQ's offline stabilization
    phases: every ``stabilization_freq`` (F) env steps, ``stabilization_steps`` (N) critic updates on the
    replay buffer as it stands, with CrossQ's own critic loss (:func:`crossq_critic_loss`), the actor and alpha
    frozen. The schedule, ``stabilize()``, the counters and the phase callbacks are SPEQ's. Not in either
    paper (docs/results/crossq.md).

    :param policy: the policy model to use (CrossQ's: ``MlpPolicy``, ...)
    :param env: the environment to learn from (if registered in Gym, can be str)
    :param stabilization_freq: the paper's F: a phase each time ``num_timesteps`` crosses a multiple of it (0: none)
    :param stabilization_steps: the paper's N: critic updates per phase
    :param learning_starts: random-action steps before learning (and before the first phase)
    :param kwargs: every other argument is CrossQ's, with its defaults
    """

    def __init__(
        self,
        policy: str | type[CrossQPolicy],
        env: GymEnv | str,
        stabilization_freq: int = STABILIZATION_FREQ,
        stabilization_steps: int = STABILIZATION_STEPS,
        learning_starts: int = LEARNING_STARTS,
        **kwargs: Any,
    ):
        self._init_stabilization(stabilization_freq, stabilization_steps, "critic")
        super().__init__(policy, env, learning_starts=learning_starts, **kwargs)

    def phase_settings(self, n_updates: int) -> PhaseSettings:
        """A phase's settings: CrossQ's batch size and discount, the plain update, no target network to update."""
        return PhaseSettings(
            n_updates=n_updates,
            batch_size=self.batch_size,
            tau=0.0,
            gamma=self.gamma,
            impl="reference",
            compile=False,
            target_update=False,
            use_sde=self.use_sde,
        )

    def _critic_loss(self, replay_data: ReplayBufferSamples) -> th.Tensor:
        return crossq_critic_loss(self.policy, replay_data, self.gamma, self.current_ent_coef())

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        """CrossQ's online updates, counted: a critic update per gradient step, the actor every ``policy_delay``."""
        before = self._n_updates
        super().train(gradient_steps, batch_size)
        self.critic_updates_online += self._n_updates - before
        self.actor_updates += self._n_updates // self.policy_delay - before // self.policy_delay
        self._record_counters()
