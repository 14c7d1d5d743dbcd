"""
What SPEQ and ``SPEQCrossQ`` share, importing neither: the offline stabilization phases on any SB3 off-policy
algorithm (``stabilization``: ``OfflineStabilization``; ``phase``: one phase's loop and its plain update;
``schedule``; ``callbacks``; ``early_stopping``: the convergence rule), the replay buffer's transitions
(``buffers``), the critics' Q-bias (``diagnostics``), the dropout mask samplers (``dropout``) and the checks.
"""
