# @package env
# The default continual sequence: cartpole balance -> balance_sparse -> swingup (task modes).
# Related tasks: fine-tuning barely forgets here (the skills transfer), so it tests transfer.
sequence: default
tasks: [cartpole-balance, cartpole-balance_sparse, cartpole-swingup]
