"""sb3-speq: SPEQ (Offline Stabilization Phases for Efficient Q-Learning) for Stable-Baselines3."""

from sb3_speq.speq import *  # noqa: F403
from sb3_speq.speq import __all__ as _speq_all

__version__ = "0.1.0"
__all__ = [*_speq_all, "__version__"]
