"""
The reproduction harness behind ``benchmarks/reproduce.py``: ``records`` (what a run writes), ``run`` (one
run), ``cluster`` (Ray), ``stats``, ``tables``, ``figures``, ``report`` and ``cli``.
"""
