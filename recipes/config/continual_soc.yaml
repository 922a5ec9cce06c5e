# Default continual run: finishes on a 2-core CPU in about 6 minutes and visibly learns.
# Every key can be overridden on the command line: python recipes/continual_soc.py algo=sac seed=1
# Other configs: --config-name benchmark (the real comparison), --config-name paper (GPU / cluster).
# Every key's type and accepted values: recipes/continual_soc_schema.py, checked before training.

defaults:
  - _self_
  - sequence: default    # the env.tasks of recipes/config/sequence/<name>.yaml (sequence=reversed_actuator)

algo: soc_moe_mer        # sac | sac_mer | soc | soc_moe | soc_moe_mer (the paper's method)
modular: false           # modular option-critic network (paper §4.3): per-component gates at every layer
seed: 0
device: cpu              # networks, loss, replay storage, collector and envs (cuda, cuda:1, ...)
num_threads: 1          # torch threads (small networks: 1 is fastest on CPU)
run_dir: ${hydra:runtime.output_dir} # hydra.run.dir below; one per job in a sweep (hydra.sweep)
resume: false            # continue the run in run_dir from its last checkpoint

env:
  # sequence (a name) and tasks (one pass, in order) come from the sequence group above;
  # env.tasks=[...] overrides the tasks: dm_control tasks, reward modes (cartpole-balance_left)
  # and physics-mode dicts, named as parse_mode names them (name: to rename), e.g.
  # 'env.tasks=[cartpole-balance,{base:cartpole-balance,gravity:[0,0,-4.9]}]'
  frames_per_task: 8000  # agent steps per task
  frame_skip: 4          # action repeat
  max_episode_steps: 250 # agent steps (1000 physics steps / frame_skip)
  observable_mode: false # oracle baseline: append the mode one-hot to the observation
  transition_context: false # append the previous observation, action and reward (infer the mode)

model:
  num_cells: 128         # width of the dense layers of actors and critics (and of MoE experts)
  num_options: 2
  num_experts: 16        # MoE experts shared across options (soc_moe*)
  k: 2                   # experts each gate routes to (topk, product_key)
  expert_hidden: 64      # modular variant: width inside each expert (plain soc_moe: model.num_cells)
  gate: topk             # topk | product_key (thousands of experts) | softmax
  sharing: components    # modular only: components | options | none
  actor_reads_context: true # false: with env.transition_context, the (intra-option) actor reads
                         # the state only; the option level and the critics read the history

loss:
  gamma: 0.99
  tau: 0.005             # SoftUpdate polyak rate
  alpha_init: 0.2
  fixed_alpha: false     # true: keep alpha = alpha_init
  termination_reg: 0.01  # xi of eq. 17
  balancing_coef: 0.01   # MoE importance + load loss weight

optim:
  lr: 1.0e-3
  batch_size: 128
  updates_per_batch: 125 # updates per collected batch (0.5 per frame)
  init_random_frames: 1000
  buffer_size: 100000
  max_grad_norm: 10.0
  max_consecutive_skips: 100 # non-finite updates are skipped; this many in a row stop the run

exploration:             # epsilon of the epsilon-greedy policy over options
  eps_init: 0.5
  eps_end: 0.05
  annealing_num_steps: 8000 # frames: the selector steps once per collected frame

mer:                     # Meta-Experience Replay (sac_mer, soc_moe_mer)
  inner_lr: 1.0e-3       # alpha: plain SGD inner steps
  within_batch_meta_lr: 1.0 # beta: within-batch Reptile rate
  across_batch_meta_lr: 0.3 # gamma: across-batch Reptile rate
  num_inner_batches: 1   # s
  inner_batch_steps: 2   # k: the current batch + k-1 memory batches
  meta_optimizer: adam   # adam | none: Adam on the Reptile displacement (see the MER docs)

continual:               # what happens at a task change (README "Continual protocol")
  replay: auto           # auto: fine_tuning, or reservoir for *_mer | fine_tuning: FIFO replay
                         # emptied at each task change | perfect_memory: nothing ever dropped
                         # (optim.buffer_size >= the stream) | reservoir: continual.memory_size
  memory_size: 6000      # every bounded memory (MER's, the reservoir baseline): 25 % of 24 000
  reset_optimizer: false # fresh optimizer state (Adam moments) at each task change
  reset_alpha: false     # entropy coefficient back to loss.alpha_init at each task change
  reset_exploration: false # option algos: the selector's epsilon back to exploration.eps_init

compile:                 # torch.compile of the updates and the policy (TorchRL sota recipes' keys)
  compile: auto          # true | false | auto: compile where inductor can build kernels here (a CPU
                         # with a C++ compiler and Python.h; CUDA with Triton), else eager, warned.
                         # Plain algos: the whole step (loss, backward, Adam, polyak); MER: the loss
  compile_mode: null     # torch.compile mode: null (default) | reduce-overhead | max-autotune
  cudagraphs: false      # CUDA graphs over the compiled step (CUDA only; plain algos)

collector:
  frames_per_batch: 250
  num_workers: 1         # > 1: MultiSyncCollector over processes
  backend: local         # local | ray | distributed (TorchRL distributed collectors)
  launcher: mp           # distributed backend: mp (local processes) | submitit (SLURM)

eval:
  interval_frames: 2000  # evaluate every task seen so far and the next one
  num_episodes: 2
  video: false           # eval videos (MUJOCO_GL=egl)
  reference_paths: []    # results.json of single-task runs from scratch, for forward transfer

logger:
  backend: wandb         # wandb | csv | none
  mode: auto             # auto (online if WANDB_API_KEY is set) | online | offline
  project: torchrl_options
  exp_name: continual_soc

checkpoint:
  interval_frames: 4000

hydra:
  run:
    dir: runs/continual_soc/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: runs/multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
