# @package env
# Reward modes whose rewards conflict: balance with the cart parked at x = -0.5, then at x = +0.5
# (same dynamics and start states; a cart parked on the wrong side earns nothing).
sequence: left_right
tasks: [cartpole-park_left, cartpole-park_right]
frames_per_task: 12000   # the same 24 000-frame stream as the default sequence
