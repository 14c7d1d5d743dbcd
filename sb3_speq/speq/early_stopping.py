"""
The stop rule's home before 0.1.0 moved it to :mod:`sb3_speq.common.early_stopping`: models saved then with an
``EarlyStopping`` load through it.
"""

from sb3_speq.common.early_stopping import EarlyStopping

__all__ = ["EarlyStopping"]
