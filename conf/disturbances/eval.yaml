# @package env.disturbances
# Disturbances of the evaluation runs: `+disturbances=eval` (each suite reads its own).
needle_slip: 0.02           # needle
slip_angle: 0.3             # needle
phantom_shift: 0.004
actuation_noise: 0.0005
camera_jitter: 0.005
latency: 1
boundary_drift: 0.004       # tissue
stiffness_variation: 0.2    # tissue
