# The paper's setting: locomotion tasks whose hidden mode changes the reward direction, with
# many experts, long budgets. Meant for a GPU machine or a cluster (hydra multirun + submitit).
#   python recipes/continual_soc.py --config-name paper device=cuda
defaults:
  - continual_soc
  - override sequence: walker_backward
  - _self_

env:
  frames_per_task: 500000
  frame_skip: 2
  max_episode_steps: 500

model:
  num_cells: 256
  num_options: 4
  num_experts: 1024
  k: 2
  expert_hidden: 64
  gate: product_key

optim:
  batch_size: 512
  updates_per_batch: 500
  buffer_size: 1000000

continual:
  memory_size: 1000000

mer:
  inner_batch_steps: 5
  num_inner_batches: 2

exploration:
  annealing_num_steps: 200000

collector:
  frames_per_batch: 1000
  num_workers: 4

eval:
  interval_frames: 50000
  num_episodes: 5

checkpoint:
  interval_frames: 50000
