# The tissue_reach task env (tdhd_rl.envs.make_env). Disturbances are off here; add +disturbances=eval.
_target_: tdhd_rl.envs.make_env
name: tissue_reach
image_size: [64, 64]        # (height, width); [480, 640] is the paper's resolution
privileged: false           # expose ("privileged", ...) for experts
observation: image          # image | state | image+state (docs/envs.md, "Observation modes")
tracker:                    # the tracker model of the tracked object state (state modes; tdhd_rl.envs.Tracker)
  sigma: 0.0005             # [m] std of the Gaussian noise per coordinate of every tracked point
  dropout: 0.0              # probability per refresh of a dropout (the report holds, tracked_valid False)
  latency: 0                # [control steps] a refresh reports the objects as they were this many steps ago
max_steps: null             # null: the task's own limit
seed: null
randomization:
  lesion_xy: 0.025          # [m] half-range of the lesion around the centre
  lesion_yaw: 0.4           # [rad] half-range of the lesion's yaw about pi/2 (pedicle toward the scissors)
  stiffness: [25.0, 40.0]   # per-trial membrane stiffness range (PyBullet mass-spring units)
  phantom_xy: 0.01          # [m] half-range of the phantom placement
disturbances:
  phantom_shift: 0.0        # [m] std of one mid-episode phantom shift (the membrane follows)
  boundary_drift: 0.0       # [m/s per unit strain] slide of the held lesion toward its pedicle
  stiffness_variation: 0.0  # extra relative half-range of the per-trial stiffness
  actuation_noise: 0.0      # [m] std of TCP target noise
  camera_jitter: 0.0        # [m] std of exterior camera eye noise
  latency: 0                # [steps] control latency
