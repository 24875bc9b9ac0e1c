"""Pure control laws and their design (paper §VI, DESIGN.md §3).

pid.py (discrete PID), laws.py (per-plane balancing + tracking cascade with saturation,
slew limit and friction compensation — the loop calls this), design.py (discrete closed
loop with the one-cycle delay, margins, LQR gain design), verify.py (nonlinear checks).
"""
