# The real comparison (hours on a CPU, minutes on a GPU box): run every algo on several seeds,
#   python recipes/continual_soc.py --config-name benchmark -m algo=sac,sac_mer,soc,soc_moe,soc_moe_mer seed=0,1,2
# and the single-task references for forward transfer (then pass them as eval.reference_paths):
#   python recipes/continual_soc.py --config-name benchmark -m algo=sac env.tasks=[cartpole-balance],[cartpole-balance_sparse],[cartpole-swingup]
defaults:
  - continual_soc
  - override sequence: cartpole4
  - _self_

env:
  frames_per_task: 50000

model:
  num_cells: 256
  num_options: 4
  num_experts: 16
  k: 2

continual:
  memory_size: 50000     # 25 % of the 200 000-frame stream

optim:
  batch_size: 256
  updates_per_batch: 250   # one update per frame
  lr: 3.0e-4

exploration:
  annealing_num_steps: 50000

eval:
  interval_frames: 5000
  num_episodes: 5

checkpoint:
  interval_frames: 10000
