# The robustness envelope of the paper's 1 m diagonal move (issue 13, README "Campaigns"):
# model mismatch of the simulated plant against the controller's design model, IMU bias
# and friction error, 5 × 5 × 5 × 5 = 625 lockstep runs of plans/1m_diag.npz.
#
#   ballbot-rt campaign campaigns/robustness.yaml --workers 2 --keep none --out runs/robustness
#
# Pass: the run completes and ends within 1 cm of the goal (5 s HOLD after t_f).
# The values bracket the edges found by one-axis probes (mass 0.5 ✗ / 0.7 ✓, inertia
# 1.5 ✓ / 2.0 ✗, IMU bias ±1 ✓ / ±2 ✗ (arm_timeout: arming needs |tilt| ≤ 2°), friction
# 0.8 ✓ / 1.2 ✗).
name: robustness
hw: ../hw_config/ballbot.yaml
plans:
  - ../plans/1m_diag.npz
settle_s: 1.0
hold_s: 5.0
axes:
  sim.mass_scale: [0.6, 0.8, 1.0, 2.0, 3.0]        # body and ball masses × this
  sim.inertia_scale: [0.5, 1.0, 1.5, 1.75, 2.0]    # body and ball inertias × this
  sim.imu_bias_deg: [-1.5, -1.0, 0.0, 1.0, 1.5]    # constant IMU offset on both angles
  sim.friction_scale: [0.5, 0.8, 1.0, 1.1, 1.2]    # Coulomb + viscous friction × this
criteria:
  final_error_m: 0.01
  expect: reached
report:
  x: sim.mass_scale
  y: sim.friction_scale
envelope: [sim.mass_scale, sim.inertia_scale, sim.imu_bias_deg, sim.friction_scale]
max_scenarios: 1000
