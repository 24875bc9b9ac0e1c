"""Offline gain design and verification of the control laws (scipy; never on the robot).

design.py: discrete closed loop with the one-cycle delay, margins, LQR gain design and the
exact cascade ↔ state-feedback mapping; verify.py: nonlinear planar closed-loop checks.
``tools/design_gains.py`` is the command-line front end.
"""
