"""sb3-speq: SPEQ (Offline Stabilization Phases for Efficient Q-Learning) for Stable-Baselines3."""

from sb3_speq.speq import (
    SPEQ,
    CnnPolicy,
    DropoutEnsembleCritic,
    MlpPolicy,
    MultiInputPolicy,
    NonFiniteLossError,
    SPEQPolicy,
    StabilizationCallback,
)

__version__ = "0.1.0"

__all__ = [
    "SPEQ",
    "CnnPolicy",
    "DropoutEnsembleCritic",
    "MlpPolicy",
    "MultiInputPolicy",
    "NonFiniteLossError",
    "SPEQPolicy",
    "StabilizationCallback",
    "__version__",
]
