# @package env.disturbances
# Disturbances of the evaluation runs: `+disturbances=eval`.
needle_slip: 0.02
slip_angle: 0.3
phantom_shift: 0.004
actuation_noise: 0.0005
camera_jitter: 0.005
latency: 1
