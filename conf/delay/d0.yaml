# @package _global_
# No inference delay: the next chunk is there the step the last one ends (`+delay=d0`; the study's d = 0)
hold_steps: 0
latency: hold
