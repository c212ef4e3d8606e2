# @package _global_
# Inference takes 3 control steps (100 ms at 30 Hz) and the arm holds its last command meanwhile
# (`+delay=hold_d3`; docs/execution.md, "Latency models")
hold_steps: 3
latency: hold
