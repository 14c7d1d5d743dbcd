from sb3_speq.speq.callbacks import StabilizationCallback
from sb3_speq.speq.phase import PhaseStats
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
