"""The on-board control laws (paper §VI, docs/DESIGN.md §3): pure, no I/O, no clock, no scipy.

pid.py (discrete PID), laws.py (per-plane balancing + tracking cascade with saturation,
slew limit and friction compensation — the loop calls this). Their offline design and
verification (scipy) is :mod:`ballbot_rt.gains`.
"""
