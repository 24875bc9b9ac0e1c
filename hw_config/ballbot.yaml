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
  # exactly onto this cascade — see ballbot_rt/gains/design.py). The script prints the
  # eigenvalues and margins at 500 Hz and 1 kHz for sim.command_delay_s and for one full
  # cycle; tests/gains/test_design.py checks them.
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
  friction_comp_torque_nm: 0.5      # near rest: ramp of the (filtered) feedback torque's sign
  # Near rest the feedback torque's sign is taken low-passed at this cutoff: raw, the IMU
  # noise in τ_fb came out × D̂_c/τ_s as current (0.54 A rms at rest instead of the linear
  # loop's 0.14 A) and kicked the resting ball into stick–slip; filtered 0.15 A
  # (tools/bench_noise.py, docs/DESIGN.md §3.5). 0 = unfiltered.
  # On sim.plant: mujoco the ball rocks ±5 mm (0.37 A) in a stick–slip limit cycle started
  # by the solver's creeping stick; no setting of these four fixes it (docs/DESIGN.md §3.5, open).
  friction_comp_filter_hz: 0.5
  heading:                  # yaw drive's PID on wrap(ψ_ref − ψ) → torque [N·m/rad] (§8.8)
    kp: 1800.0              # I_yaw ω² at ω ≈ 30 rad/s (I_yaw = 2 kg·m²)
    ki: 4000.0
    kd: 96.0                # 2 ζ ω I_yaw, ζ ≈ 0.8; on ψ̇_ref − ψ̇ (yaw gyro)
    integral_limit: 30.0    # N·m
    derivative_on: error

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
  sensor_max_yaw_rate_dps: 300.0    # |yaw rate| beyond: implausible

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
    DRIVE_CMD: 0x101        # the x and y drives' group command
    DRIVE_Z_CMD: 0x103      # the yaw drive's frames: scheduled only with drive.yaw
    IMU_ANGLES: 0x181
    IMU_RATES: 0x182
    DRIVE_X_STATUS: 0x191
    DRIVE_Y_STATUS: 0x192
    DRIVE_Z_STATUS: 0x193
    HEARTBEAT_CONTROLLER: 0x701
    HEARTBEAT_IMU: 0x702
    HEARTBEAT_DRIVE_X: 0x703
    HEARTBEAT_DRIVE_Y: 0x704
    HEARTBEAT_DRIVE_Z: 0x705
  heartbeat_period_s: 0.1
  max_delta_counter: 2

drive:
  encoder_counts_per_rev: 16384
  watchdog_s: 0.05
  current_lag_s: 0.0005
  yaw: false                # a yaw drive (node drive_z, DRIVE_Z_*; docs/DESIGN.md §8.8)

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
  initial_yaw_deg: 0.0      # body yaw at start; plans are in the frame of the IMU's yaw 0
  imu_yaw_noise_deg: 0.0    # yaw noise/rate noise: off so the planar lockstep run is unchanged
  imu_yaw_rate_noise_dps: 0.0
  faults: []
  # Plant backend (docs/DESIGN.md §8.1): planar = Eq. 1 per plane (sim/plant.py);
  # mujoco = one rigid body on a ball in 3-D (sim/mujoco_plant.py). --plant overrides it.
  plant: planar
  # --- MuJoCo plant only (docs/DESIGN.md §8.3 says why each value) ---
  mujoco_substeps: 4                     # RK4 steps per period: 0.5 ms, the command delay's grid
  floor_friction: [1.0, 0.01, 0.0]       # ball–floor: sliding, torsional [m], rolling [m]
  contact_solref: [0.001, 1.0]           # contact time constant [s] (≥ 2 steps), damping ratio
  contact_solimp: [0.99, 0.999, 0.0001]  # impedance d_min, d_max, width [m]: ball sinks ≈ 2 µm
  # SYNC → command time: a simulated drive applies a command this long after the SYNC its
  # measurement answered (lockstep; real time: when it arrives), and the load-time gain
  # check uses it (docs/DESIGN.md §4.7). The real loop's, measured with the in-process bus
  # (`.venv/bin/python tools/bench_loop.py --latency`, 2-core VM under load): p50 0.16 ms,
  # p99 0.28 ms with the simulator inline; 0.40 / 0.84 ms with it on its own thread (GIL).
  # Rounded up to the plant's 0.5 ms sub-step (the simulator applies whole sub-steps).
  # A CAN bus adds the frames' wire time (~0.5 ms of SYNC + answers at 1 Mbit/s).
  # 0 ≤ d ≤ one period; `cycle` = one full period (the gain design's bound).
  command_delay_s: 0.0005
