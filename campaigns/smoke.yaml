# A small campaign for the test suite (tests/app/test_campaign.py): 24 short lockstep runs.
# ballbot-rt campaign campaigns/smoke.yaml --workers 2 --out /tmp/smoke
name: smoke
hw: ../hw_config/ballbot.yaml
plans:
  - static: [0.05, 0.05]        # planned at the start (t_f ≈ 4 s), into OUT/plans/
settle_s: 0.5
hold_s: 1.0
axes:                           # any hw_config key by dotted path → its values
  sim.mass_scale: [0.9, 1.0, 1.1]
  sim.seed: [1, 2]
faults:
  - none
  - fault: silent@1:node=imu    # the IMU falls silent mid-move
    expect: fault:sensor_timeout
pushes:
  - none
  - push@1.5:torque=20,duration=0.1
criteria:
  final_error_m: 0.02
  max_tracking_m: 0.05
  expect: reached
report:
  x: sim.mass_scale
  y: sim.seed
envelope: [sim.mass_scale]
max_scenarios: 100
