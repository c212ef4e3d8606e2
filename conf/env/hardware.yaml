# The hardware env (tdhd_rl.envs.hardware.make_hardware_env; docs/hardware.md).
#   backend=realman  : the robot through RealMan's SDK (pip install "tdhd_rl[hardware]"); set
#                      addresses, cameras and every limit below for YOUR platform first
#   backend=emulator : the same SDK against the loopback controller emulator (simulated arms,
#                      real time): a dry run of the whole deployment path on any machine
#   backend=sim      : SimDriver (lockstep simulation, no pacing)
_target_: tdhd_rl.envs.hardware.make_hardware_env
backend: emulator
name: needle                 # task: stages, instructions and time limit (tdhd_rl.envs.TASKS)
observation: image           # image | state | image+state (state: the object tracker's report instead of the views)
image_size: [64, 64]         # (height, width) every camera must deliver (= the policy's)
seed: 0                      # object placement at each reset (emulator / sim only)
addresses:                   # one controller per arm (RealMan default port 8080)
  left: [192.168.1.18, 8080]
  right: [192.168.1.19, 8080]
sdk:
  timeout_ms: 100            # SDK reply timeout (rm_set_timeout); the SDK default is 500 ms
  follow: false              # rm_movej_canfd high-following mode needs a <= 10 ms period; 30 Hz uses false
hardware:                    # tdhd_rl.envs.hardware.HardwareConfig
  control_hz: 30.0
  max_steps: null            # null: the task's limit
  watchdog_timeout: null     # [s] null: two control periods (66.7 ms at 30 Hz)
  max_state_age: 0.1         # [s] older robot state: stop, end the episode
  max_frame_age: 0.2         # [s] older camera frames: stop, end the episode
  read_retries: 3            # timeouts retried before giving up
  reconnects: 2              # reconnect attempts after a lost connection
  home_tolerance: 0.01       # [rad]
  home_timeout: 15.0         # [s]
  pace: true                 # deadline-paced 30 Hz loop (false only for lockstep simulation)
  diagnostics: true          # ("hardware", ...) entries: command sent, clamp flags, ages, overruns
limits:                      # tdhd_rl.envs.hardware.SafetyLimits: SET THESE FOR YOUR ROBOT
  joint_lower: null          # [rad] x6; null: the URDF's limits minus joint_margin
  joint_upper: null
  joint_margin: 0.02         # [rad]
  max_joint_velocity: 1.0    # [rad/s] scalar or x6
  max_joint_acceleration: 10.0   # [rad/s^2] scalar or x6
  workspace_low: [-0.12, -0.12, 0.021]   # [m] TCP box in the world frame
  workspace_high: [0.12, 0.12, 0.20]
  soft_margin: 0.01          # [m] outward motion slows inside this band
  instrument_low: 0.0        # [rad] jaw range
  instrument_high: 0.7
  max_instrument_speed: 4.0  # [rad/s]
cameras: null                # {exterior: {_target_: your.RGBDSource, ...}, left_wrist: ..., right_wrist: ...};
                             # null: the simulated views (emulator / sim only)
object_tracker: null         # {_target_: your.ObjectTracker, ...} (state modes, realman); null: the simulated
                             # tracker (emulator / sim only), with the tracker model below
tracker:                     # tdhd_rl.envs.Tracker of the simulated tracker (emulator / sim)
  sigma: 0.0005              # [m] position noise std per coordinate
  dropout: 0.0               # probability per refresh that the report holds, tracked_valid False
  latency: 0                 # [control periods]
faults: null                 # e.g. {drop_rate: 0.05, latency: 0.005}: FaultInjectingDriver around the backend
