"""SPEQ's offline stabilization phases on sb3-contrib's CrossQ (not in either paper)."""

from sb3_speq.crossq.speq_crossq import SPEQCrossQ, crossq_critic_loss

__all__ = ["SPEQCrossQ", "crossq_critic_loss"]
