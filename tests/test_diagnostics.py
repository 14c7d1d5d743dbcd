"""Per-phase diagnostics: the Q-bias against Monte-Carlo returns, the phase hook, windowed losses."""

import re

import numpy as np
import pytest
import torch as th

from sb3_speq import SPEQ
from sb3_speq.common.callbacks import StabilizationCallback
from sb3_speq.common.diagnostics import q_bias
from tests.conftest import tiny_kwargs


def _model(gamma: float = 0.5) -> SPEQ:
    return SPEQ(
        "MlpPolicy",
        "Pendulum-v1",
        gamma=gamma,
        learning_starts=0,
        stabilization_freq=0,
        seed=0,
        policy_kwargs={"net_arch": [16], "dropout_rate": 0.5},
    )


def _add_episode(model: SPEQ, rewards: list[float], truncated: bool, rng: np.random.Generator) -> None:
    for t, reward in enumerate(rewards):
        last = t == len(rewards) - 1
        model.replay_buffer.add(
            rng.normal(size=(1, 3)).astype(np.float32),
            rng.normal(size=(1, 3)).astype(np.float32),
            rng.uniform(-1, 1, size=(1, 1)).astype(np.float32),
            np.array([reward]),
            np.array([last]),
            [{"TimeLimit.truncated": last and truncated}],
        )


def test_q_bias_against_hand_computed_returns():
    model = _model(gamma=0.5)  # a truncated episode then loses its last 5 states (0.5^5 <= 0.05)
    rng = np.random.default_rng(0)
    _add_episode(model, [1.0, 1.0, 1.0], truncated=False, rng=rng)  # returns 1.75, 1.5, 1
    _add_episode(model, [2.0] * 8, truncated=True, rng=rng)  # first 3 kept: 2 (1 - 0.5^8) / 0.5 ...
    buffer = model.replay_buffer
    truncated_returns = [sum(2.0 * 0.5**k for k in range(8 - t)) for t in range(3)]
    expected_mc = np.mean([1.75, 1.5, 1.0, *truncated_returns])
    rows = [0, 1, 2, 3, 4, 5]
    with th.no_grad():
        model.critic.set_training_mode(False)
        q = th.stack(model.critic(th.as_tensor(buffer.observations[rows, 0]), th.as_tensor(buffer.actions[rows, 0])))
    model.critic.set_training_mode(True)
    result = q_bias(model)
    assert result["n_states"] == 6
    assert result["mc_return"] == pytest.approx(expected_mc)
    assert result["q_mean"] == pytest.approx(q.mean().item(), rel=1e-5)
    assert result["q_min"] == pytest.approx(q.min(dim=0).values.mean().item(), rel=1e-5)
    assert result["bias"] == pytest.approx(q.mean().item() - expected_mc, rel=1e-5)
    assert result["normalized_bias"] == pytest.approx(result["bias"] / expected_mc)
    assert model.critic.training, "the critic's mode is restored"
    # dropout off: two evaluations agree exactly
    assert q_bias(model)["q_mean"] == result["q_mean"]
    # only the newest episodes are used
    assert q_bias(model, n_episodes=1)["n_states"] == 3


def test_q_bias_without_complete_episode_is_nan():
    model = _model()
    rng = np.random.default_rng(0)
    model.replay_buffer.add(
        np.zeros((1, 3), np.float32),
        np.zeros((1, 3), np.float32),
        np.zeros((1, 1), np.float32),
        np.array([1.0]),
        np.array([False]),
        [{}],
    )
    assert q_bias(model)["n_states"] == 0 and np.isnan(q_bias(model)["bias"])
    _add_episode(model, [1.0], truncated=False, rng=rng)
    assert q_bias(model)["n_states"] == 2  # the open transition belongs to the episode that ends here


def test_phase_hook_sees_every_phase_and_replaces_the_default_schedule():
    seen: list[tuple[int, int, dict]] = []

    class Record(StabilizationCallback):
        def on_phase_end(self, stats: dict[str, float]) -> None:
            seen.append((self.model.num_timesteps, self.model.n_stabilization_phases, stats))

    model = SPEQ(
        "MlpPolicy",
        "Pendulum-v1",
        learning_starts=100,
        stabilization_freq=100,
        stabilization_steps=20,
        seed=0,
        policy_kwargs={"net_arch": [16]},
    )
    model.learn(300, callback=[Record()])
    assert [(t, p) for t, p, _ in seen] == [(100, 1), (200, 2), (300, 3)]
    assert model.n_stabilization_phases == 3, "no second, default schedule ran beside the user's"
    for _, _, stats in seen:
        for key in ("critic_loss_start", "critic_loss_end", "q_bias_before", "q_bias_after", "mc_return"):
            assert key in stats


def test_phase_stats_are_a_read_only_mapping_of_the_logged_names() -> None:
    """``dict(stats)`` and ``list(stats)`` work (they raised KeyError: 0), with the attributes and ``as_dict``."""
    model = SPEQ("MlpPolicy", "Pendulum-v1", learning_starts=50, seed=0, policy_kwargs={"net_arch": [8]})
    model.learn(60)
    stats = model.stabilize(10)
    assert dict(stats) == stats.as_dict() and list(stats) == list(stats.as_dict())
    assert len(stats) == len(stats.as_dict()) and stats["updates"] == stats.updates == 10
    assert stats.get("val_best") is None and "seconds" in stats and 0 not in stats
    with pytest.raises(KeyError):
        stats["no_such_figure"]
    with pytest.raises(TypeError):
        stats["updates"] = 3  # type: ignore[index]


@pytest.mark.parametrize(("n_updates", "window"), [(600, 300), (1_200, 500), (7, 3)])
def test_phase_losses_average_fixed_windows(n_updates: int, window: int) -> None:
    """critic_loss_start / _end: the first and the last min(500, updates // 2) updates, whatever the blocks."""
    model = SPEQ(
        "MlpPolicy",
        "Pendulum-v1",
        learning_starts=100,
        stabilization_freq=0,
        stabilization_impl="reference",
        seed=0,
        policy_kwargs={"net_arch": [16]},
    )
    model.learn(200)
    losses: list[float] = []
    critic_loss = model._critic_loss

    def recording(*args, **kwargs):  # type: ignore[no-untyped-def]
        loss = critic_loss(*args, **kwargs)
        losses.append(loss.item())
        return loss

    model._critic_loss = recording  # type: ignore[method-assign]
    stats = model.stabilize(n_updates)
    assert len(losses) == n_updates
    assert stats["critic_loss_start"] == pytest.approx(np.mean(losses[:window]), rel=1e-5)
    assert stats["critic_loss_end"] == pytest.approx(np.mean(losses[-window:]), rel=1e-5)


def test_the_verbose_line_says_why_there_is_no_q_bias_and_shows_two_loss_windows(capsys: pytest.CaptureFixture[str]) -> None:
    # Pendulum's episodes are cut at 200 steps, shorter than the 299-step truncation margin of the Q-bias
    model = SPEQ("MlpPolicy", "Pendulum-v1", **tiny_kwargs(learning_starts=0, stabilization_freq=0), verbose=1)
    model.learn(300)
    capsys.readouterr()
    model.stabilize(300)
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "nan" not in line and "Q-bias n/a" in line
    match = re.search(r"critic loss (\S+) -> (\S+),", line)
    assert match is not None and match.group(1) != match.group(2)  # the first and the last 150 updates
