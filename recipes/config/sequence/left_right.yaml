# @package env
# Reward modes whose rewards conflict: balance with the cart parked at x = -0.5, then at x = +0.5
# (same dynamics and start states; a cart parked on the wrong side earns nothing).
sequence: left_right
tasks: [cartpole-park_left, cartpole-park_right]
# 20 000 frames per task (a 40 000-frame stream, longer than the other sequences' 24 000): with
# 12 000, sac learned park_left only to 0.40 and so had nothing to forget (README).
frames_per_task: 20000
