# CMU ballbot — hardware configuration (SI units unless the key names another unit).
# Loaded and validated by ballbot_rt.config.load_config: unknown/missing keys are errors.

model:                      # Table I of the paper
  m_body_kg: 51.663
  m_ball_kg: 2.437
  r_ball_m: 0.1058
  l_com_m: 0.69
  i_body_kgm2: 37.1873
  i_ball_kgm2: 0.0174
  d_coulomb_nm: 4.39        # Coulomb friction torque, ball–body joint
  d_viscous_nms: 0.1772     # viscous friction, N·m·s/rad
  g_mps2: 9.81
  i_body_yaw_kgm2: 2.0      # not in Table I: body inertia about its long axis (estimate, §8)

limits:
  max_tilt_deg: 5.0         # the planner keeps |φ| below this
  max_current_a: 20.0       # per drive (x, y)
  torque_per_amp_nm: 2.5    # ball–body torque per motor ampere, gearing included
  max_speed_mps: 1.0        # the planner keeps |ẋ| below this

control:
  rate_hz: 500.0
  # Gains: `tools/design_gains.py --write hw_config/ballbot.yaml` (discrete LQR at 500 Hz
  # with the one-cycle delay, integral action on θ, ±20 % mass/inertia plants, mapped
  # exactly onto this cascade — see ballbot_rt/control/design.py). The script prints the
  # eigenvalues and margins at 500 Hz and 1 kHz; tests/control/test_design.py checks them.
  balance:                  # inner PID on e = ℓ sin φ_d − ℓ sin φ  →  τ [N·m/m]
    kp: 1158.8
    ki: 0.0                 # keep 0: θ's integrator already removes offsets
    kd: 543.44
    integral_limit: 10.0
    derivative_filter_hz: 0.0
    derivative_on: error    # ℓ cos φ_d φ̇_p − ℓ cos φ φ̇ (gyro rate; no lag along a plan)
  tracking:                 # outer PID on θ_p − θ  →  φ_c [rad/rad]
    kp: 0.021418
    ki: 0.0076642
    kd: 0.02012
    integral_limit: 0.02    # rad of φ_c (1.1°): covers D_c/k_φ and an IMU bias of ~1°
    derivative_filter_hz: 0.0
    derivative_on: error    # θ̇_p − θ̇ (encoder velocity)
  phi_c_limit_deg: 3.0      # saturation of the tracking compensation φ_c (Eq. 15)
  current_slew_a_per_s: 2000.0
  feedforward: false        # add the plan's τ_ff (Eq. 14); off on hardware
  current_headroom: 0.8     # the controller uses at most this fraction of max_current_a
  # Coulomb friction compensation (D_c = 4.39 N·m, Table I): without it the ball hunts in
  # stick–slip cycles of ~2–3 cm, with it ~±(D_c − this)/k_θ. Keep it below the robot's
  # real Coulomb friction (identify it first on hardware): here 0.96 D_c.
  friction_comp_nm: 4.2
  friction_comp_speed_radps: 0.01   # above: sgn(θ̇); below: blend to the feedback's sign
  friction_comp_torque_nm: 1.0      # near rest: ramp of the feedback torque's sign

safety:
  tilt_limit_deg: 12.0
  tilt_rate_limit_dps: 60.0
  sensor_deadline_fraction: 0.5
  sensor_timeout_cycles: 5
  stale_limit_cycles: 5
  crc_error_budget: 10      # per second
  heartbeat_timeout_s: 0.5
  overrun_in_a_row: 5
  overrun_per_second: 50
  max_tracking_error_m: 0.25
  arm_upright_deg: 2.0
  arm_hold_s: 0.2
  arm_timeout_s: 5.0
  stop_ramp_s: 0.2
  sensor_max_angle_deg: 32.0        # |pitch|, |roll| beyond: IMU saturated (wire ±32.767°)
  sensor_max_rate_dps: 300.0        # |body rate| beyond: implausible
  sensor_max_ball_speed_radps: 30.0 # |ball rate| beyond: implausible (≈ 3.2 m/s)

can:
  interface: socketcan      # the robot; tests and --sim use the in-process virtual bus
  channel: can0
  bitrate: 1000000
  receive_own_messages: false
  use_can_rc: false
  dbc: ballbot.dbc
  nodes:                    # E2E sender ids (4 bits)
    controller: 1
    imu: 2
    drive_x: 3
    drive_y: 4
  ids:                      # 11-bit; lower id = higher priority. Defaults = ballbot.dbc
    ESTOP: 0x001
    SYNC: 0x080
    DRIVE_X_CMD: 0x101
    DRIVE_Y_CMD: 0x102
    IMU_ANGLES: 0x181
    IMU_RATES: 0x182
    DRIVE_X_STATUS: 0x191
    DRIVE_Y_STATUS: 0x192
    HEARTBEAT_CONTROLLER: 0x701
    HEARTBEAT_IMU: 0x702
    HEARTBEAT_DRIVE_X: 0x703
    HEARTBEAT_DRIVE_Y: 0x704
  heartbeat_period_s: 0.1
  max_delta_counter: 2

drive:
  encoder_counts_per_rev: 16384
  watchdog_s: 0.05
  current_lag_s: 0.0005

sim:
  substeps: 4
  seed: 1
  friction: true
  coulomb_smoothing_radps: 0.001
  imu_noise_deg: 0.01
  imu_rate_noise_dps: 0.05
  imu_bias_deg: 0.0
  imu_latency_cycles: 0
  mass_scale: 1.0
  inertia_scale: 1.0
  friction_scale: 1.0
  fall_tilt_deg: 30.0
  initial_tilt_deg: [0.0, 0.0]
  faults: []
