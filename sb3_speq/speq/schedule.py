"""The schedule's home before 0.1.0 moved it to :mod:`sb3_speq.common.schedule`: models saved then load through it."""

from sb3_speq.common.schedule import PhaseSchedule

__all__ = ["PhaseSchedule"]
