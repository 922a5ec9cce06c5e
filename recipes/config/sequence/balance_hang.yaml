# @package env
# Reward modes whose rewards conflict: balance the pole upright, then keep it hanging down still
# (same dynamics and start states, the pole's target turned upside down: what one task rewards
# the other does not). With the mode hidden one policy cannot serve both.
sequence: balance_hang
tasks: [cartpole-balance, cartpole-hang]
frames_per_task: 12000   # the same 24 000-frame stream as the default sequence
