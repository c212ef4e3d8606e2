# @package _global_
# Inference takes 3 control steps and the arm keeps executing the running chunk meanwhile; the new
# chunk, predicted from the observation when inference started, takes over at its step 3
# (`+delay=concurrent_d3`; with rtc.enabled=true, real-time chunking's inpainting)
hold_steps: 3
latency: concurrent
