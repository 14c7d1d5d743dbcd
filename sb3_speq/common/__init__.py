"""
Building blocks of the SPEQ algorithm: the replay buffer's transitions (``buffers``, on SB3's buffers), the
critics' Q-bias (``diagnostics``, of an SB3 model) and the dropout mask samplers (``dropout``, torch only).
"""
