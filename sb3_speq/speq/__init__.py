from sb3_speq.common.callbacks import StabilizationCallback
from sb3_speq.common.phase import PhaseStats
from sb3_speq.speq.policies import CnnPolicy, DropoutEnsembleCritic, MlpPolicy, MultiInputPolicy, SPEQPolicy
from sb3_speq.speq.speq import SPEQ, NonFiniteLossError

__all__ = [
    "SPEQ",
    "CnnPolicy",
    "DropoutEnsembleCritic",
    "MlpPolicy",
    "MultiInputPolicy",
    "NonFiniteLossError",
    "PhaseStats",
    "SPEQPolicy",
    "StabilizationCallback",
]
