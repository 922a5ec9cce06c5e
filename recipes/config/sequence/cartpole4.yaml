# @package env
# The benchmark config's four cartpole task modes (dense and sparse balance and swing-up).
sequence: cartpole4
tasks: [cartpole-balance, cartpole-balance_sparse, cartpole-swingup, cartpole-swingup_sparse]
