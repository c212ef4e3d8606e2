# @package env.disturbances
# No disturbances (the env's own settings, all off): `+disturbances=none`, the study's baseline
# condition beside `+disturbances=eval`.
