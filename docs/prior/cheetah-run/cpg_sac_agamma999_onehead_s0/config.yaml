experiment:
  name: cpg_sac
  modules:
  - sac2-nn256
  fixed:
  - cpg
  mode: episodic
  bc_coef: 0.1
  weighting: per_decision_self_normalized
  value_loss: weighted
seed: 0
run_dir: /work/main/runs/prior/cheetah-run/cpg_sac_agamma999_onehead_s0
env:
  task: cheetah-run
  backend: dm_control
  max_episode_steps: null
agent:
  beta: 0.25
  hold_steps: 1
  bc_coef: 0.1
  bc_relative: false
  bc_states: null
  gamma: 0.99
  tau: 0.005
  seq_len: 300
  num_sequences: 4
  sequence_sampler: window
  exploration_scale: 0.3
  fixed_exploration_scale: 0.1
  lr:
    sac: 0.0003
    sac2: 0.0003
    dpg: 0.001
    reinforce: 0.0001
    fixed: 0.003
    arbiter: 0.0003
    sac_rbf: 0.01
    sac2_rbf: 0.01
    dpg_rbf: 0.001
    reinforce_rbf: 0.001
  rbf_fit_frames: 1000
  num_qvalue_nets: 1
  mixing_value: soft
  mixing_source: arbiter
  fixed_values: train
  arbiter:
    preset: NN256
    num_qvalue_nets: 1
    samples: 0
    bootstrap: module
    scale: gap
    gap_decay: 0.99
    n_steps: 50
    acted_only: true
    recent_frames: 20000
    gamma: 0.999
  calibrate:
    every_frames: 0
    episodes: 1
  weighting: per_decision_self_normalized
  value_loss: target
  truncation: 10.0
  max_grad_norm:
    reinforce: 10.0
  module_options: {}
  schedule:
    retire_below: 0.0
    window_frames: 5000
    queue: []
    min_modules: 1
collector:
  total_frames: 30000
  num_envs: 1
  parallel: true
  workers: 1
  frames_per_batch: 1000
  updates_per_frame: 1
  init_random_frames: 0
  max_seconds: null
learner:
  mode: sync
  backend: processes
  groups: approximator
  sync_every: 50
  max_lag: null
  ray_init:
    address: local
    num_cpus: null
    include_dashboard: false
    _node_ip_address: 127.0.0.1
  placement: null
buffer:
  capacity: 1000000
  batch_size: 256
eval:
  every_frames: 10000
  episodes: 5
  max_episode_steps: 1000
  same_initial_states: true
  batched: true
  stochastic_modules: true
  video: false
  video_modules: false
  video_width: 256
  video_height: 192
  video_frame_skip: 2
  video_fps: null
checkpoint:
  every_frames: 10000
logger:
  backend: csv
  progress: false
mass_change:
  frame: null
  body: torso
  scale: 3.0
threads: 1
device: cpu
compile: false
