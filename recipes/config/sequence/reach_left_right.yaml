# @package env
# Reward modes whose rewards conflict: the point mass reaches a target at x = -0.15, then one at
# x = +0.15 (same dynamics and start states). Resting on one target earns 0.16 of the other's
# reward per step, halfway between them 0.69: the modes are hidden, so one policy cannot serve
# both, and the best it can do for both is a compromise.
sequence: reach_left_right
tasks: [point_mass-reach_left, point_mass-reach_right]
frames_per_task: 12000   # the same 24 000-frame stream as the default sequence
