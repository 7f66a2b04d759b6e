# CRAIL recipe configuration. The defaults are the README's main job
# (`make train`): a short CRAIL run on HalfCheetah-v5 with the paper's six
# modules. Switch experiment, task and backend from the command line:
#   python recipes/train.py experiment=clis env.task=walker2d env.backend=dm_control
defaults:
  - experiment: crail
  - _self_

seed: 0
run_dir: runs/${experiment.name}_${env.task}_${env.backend}_s${seed}

env:
  task: halfcheetah          # hopper | halfcheetah | walker2d | ant, or a raw id (HalfCheetah-v5, cheetah-run)
  backend: gymnasium         # gymnasium | dm_control
  max_episode_steps: null    # training episodes; null: the task's own limit (1000 steps), or T = agent.seq_len
                             # in episodic experiments (Alg. 2 runs episodes of T steps)

agent:
  beta: 0.05                 # inverse temperature of the mixing weights (Eq. 2)
  hold_steps: 1              # stepwise experiments: a selected module acts this many steps before the next
                             # selection (1: every step, Alg. 1; more keeps a stateful controller's gait whole)
  bc_coef: 0.1               # eta, weight of the behaviour-cloning KL (Eq. 6, 17); 0 = CLIS
  bc_relative: false         # true: SAC modules' policy term divided by its batch's mean |Q|, as torchrl's TD3BCLoss,
                             # so bc_coef weighs the KL against a term of unit scale (docs/losses.md); false: Eq. 17
  bc_states: null            # estimate the BC KL at most at this many states of each batch (null: every
                             # state, the paper's; 256 cuts the mixture's sample of a 1,200-step sequence batch)
  gamma: 0.99                # discount
  tau: 0.005                 # target-network smoothing (Alg. 4-5, line 7/5)
  seq_len: 300               # T, the REINFORCE sequence length (section 4.1)
  num_sequences: 4           # K, sequences per REINFORCE update
  sequence_sampler: window   # window: T steps from any start, past the episode's end masked (any task);
                             # slice: T steps inside one trajectory (torchrl SliceSampler; none on tasks
                             # whose episodes end before T)
  exploration_scale: 0.3     # pre-tanh std of the DPG exploration density
  fixed_exploration_scale: 0.1  # pre-tanh std of the fixed controllers' exploration density: the shipped
                             # HalfCheetah CPG returns ~3,000-3,500 over 1,000 steps at 0.1, ~100 at 0.3 (it falls)
  lr:                        # Adam step sizes by algorithm, and by algorithm_approximator (most specific wins)
    sac: 3.0e-4
    sac2: 3.0e-4             # the modern SAC module (torchrl's SAC recipe)
    dpg: 1.0e-3
    reinforce: 1.0e-4
    fixed: 3.0e-3            # the V of fixed controllers (returns of hundreds: docs/learner.md)
    arbiter: 3.0e-4          # the arbiter's Q (mixing_source=arbiter)
    sac_rbf: 1.0e-2          # RBF readouts start at 0 and move by ~lr per update (docs/approximators.md)
    sac2_rbf: 1.0e-2
    dpg_rbf: 1.0e-3
    reinforce_rbf: 1.0e-3    # (these equal the library's DEFAULT_LR; a test keeps them so)
  rbf_fit_frames: 1000       # with RBF modules: updates start after this many frames (or the random warm-up),
                             # once the RBF inputs are fitted to the range observed so far
                             # (docs/approximators.md); 0: never fit
  num_qvalue_nets: 1         # the paper's SAC has one Q network (sac2 modules always have two)
  mixing_value: soft         # V_i of SAC modules in Eq. 2: soft (the paper's) | no_entropy (soft V less
                             # alpha * H / (1 - gamma); over-corrects early in training: docs/losses.md); own only
  mixing_source: own         # where Eq. 2's values come from: own (each module's own V_i, the paper's) | arbiter
                             # (one critic Q scores every module's action, trained on the buffer: docs/learner.md)
  fixed_values: train        # a fixed controller's own V (Eq. 7): train (the paper's) | skip (mixing_source=arbiter
                             # only: Eq. 2 reads the arbiter's scores, so its V would go unread; docs/learner.md)
  arbiter:                   # mixing_source=arbiter: its critic and how its scores become weights
    preset: NN256            # its Q network: NN256 (256, 256) | NN (400, 300) | RBF | ...
    num_qvalue_nets: 1       # Q heads; scores and targets take their minimum (pessimism) when > 1
    samples: 0               # action draws per module scored (fixed draws); 0: each module's mean action
    bootstrap: module        # TD target at x': mixture (sum_i alpha_i Q(x', a_i)) | max (max_i Q(x', a_i), as IBRL) | module (head i: Q_i(x', a_i), module i's own return)
    scale: none              # none: softmax(beta * Q) | gap: softmax(beta * (Q_i - mean_j Q_j) / running mean gap)
    gap_decay: 0.99          # smoothing of the running gap per update (scale=gap)
    n_steps: 1               # steps of its TD target: 1 (TD(0)) | n > 1: windows of n stored steps, each module's head
                             # summing the rewards of the steps that module acted before bootstrapping (docs/learner.md)
    acted_only: false        # true: each module's head is fitted only at the steps that module acted (bootstrap=module;
                             # no head extrapolates to the other modules' actions)
    recent_frames: 0         # n_steps > 1: > 0 starts its windows among the last that many stored steps, so that their
                             # n-step returns are those of the modules' recent policies; 0: the whole buffer
    gamma: null              # its own discount, the horizon over which it ranks the modules; null: agent.gamma
                             # (episodic selection keeps a module for a whole episode: 0.999 weighs 1,000 steps)
  calibrate:                 # calibrated mixing values (docs/learner.md): every every_frames frames, each module acts
    every_frames: 0          # alone for `episodes` episodes on the evaluation env, and its bias b_i, the mean of
    episodes: 1              # V_i(x_t) - G_t over them, is subtracted from its V_i in Eq. 2; 0: never (the paper's Eq. 2).
                             # Those env steps count as frames (train/calibration_frames); mixing_source=own only
  weighting: per_decision_self_normalized  # REINFORCE importance weights (docs/losses.md): per-decision
                             # (each reward by the ratio up to its step) or per sequence (Eq. 4, the paper's),
                             # x multiple | truncated | self_normalized
  value_loss: target         # V of REINFORCE and fixed controllers: target (Eq. 7, V on the weighted return) |
                             # weighted (V on the return, each window weighted by min(1, rho); the cpg experiment's) |
                             # self_normalized (V on the return, each window weighted by K rho / sum rho)
  truncation: 10.0           # C of the truncated ratio min(rho, C)
  max_grad_norm:             # gradient-norm clipping by algorithm or algorithm_approximator; a module of no
    reinforce: 10.0          # key is not clipped (as torchrl's SAC and DDPG recipes). A number clips every module.
  module_options: {}         # module name -> its own gamma, lr, tau, max_grad_norm over the values above, e.g.
                             # +agent.module_options.sac2_nn256_short.gamma=0.9 with experiment.modules=[sac2-nn256:short,sac2-nn256:long]
  schedule:                  # a changing set of modules (section 5; docs/learner.md, "A changing set of modules")
    retire_below: 0.0        # 0: the set never changes; else a module whose mean weight stayed below this over the
    window_frames: 5000      # last window_frames frames (and that joined at least that long ago) retires, and
    queue: []                # the next module of the queue (descriptions, e.g. [sac2-nn256]) takes its place;
    min_modules: 1           # with the queue empty, modules retire while more than min_modules remain. Each
                             # change: run_dir/logs/module_set.csv (frame, change, module, reason)

collector:
  total_frames: 6000         # environment steps in all
  num_envs: 1                # envs stepped side by side into the one buffer (1: a single env, as the paper); with
                             # sequence modules, capacity and frame counts must be multiples of frames_per_batch
  parallel: true             # with num_envs > 1: torchrl ParallelEnv (one process per env) | false: SerialEnv
  workers: 1                 # collector processes, one env each, feeding the one buffer (torchrl MultiSyncCollector;
                             # the policy's parameters are sent to them after every update phase); not with num_envs > 1
  frames_per_batch: 50       # steps collected between update phases
  updates_per_frame: 1.0     # gradient updates of every module per collected step (Alg. 1: one per step)
  init_random_frames: 0      # uniform random actions first, and no updates until then (torchrl's
                             # init_random_frames); stored with their true density 2^-d
  max_seconds: null          # wall-clock budget of training (collection and updates; evaluations and checkpoints
                             # do not count), over all of a run's starts: it stops after the first batch past it;
                             # null: total_frames only. For runs of equal time (bench/async_vs_sync.py)

learner:
  mode: sync                 # sync: every module updated in the training loop, one after the other (Alg. 1) |
                             # async: each group of modules trains in a worker on its own clock (docs/scale.md)
  backend: processes         # async workers: processes (this machine, torch.multiprocessing) | ray (Ray tasks)
  groups: approximator       # modules that share a worker: module (one each) | approximator (one per approximator,
                             # the fixed controllers together) | all (one worker) | a list of lists of module names
  sync_every: 50             # a worker publishes a module's parameters every this many of its updates (its version:
                             # its update count); the collector pulls the latest published before every batch
  max_lag: null              # null: the collector never waits for a learner | L (>= sync_every - 1): before every
                             # batch it waits until every module has published at least (update ceiling - L) updates
  ray_init:                  # backend=ray, no Ray instance connected yet: ray.init's arguments (null ones left out);
    address: local           # a new instance on this machine, loopback only, no dashboard. A cluster: address=auto,
    num_cpus: null           # include_dashboard=null, _node_ip_address=null, and RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=1 (docs/scale.md)
    include_dashboard: false
    _node_ip_address: 127.0.0.1
  placement: null            # backend=ray: null (each learner wherever Ray puts it) | per group of `groups`, in their
                             # order, a Ray custom resource name (its learner runs on a node started with
                             # --resources='{"<name>": 1}') or null (anywhere); the hub then stays on this node

buffer:
  capacity: 1000000          # replay size D
  batch_size: 256            # transitions per SAC / DPG update

eval:
  every_frames: 2000         # evaluate every module alone, and the mixture (greedy and stochastic)
  episodes: 1                # episodes per evaluation (10 in the paper and the experiment configs'
                             # documented commands; the short main job uses fewer)
  max_episode_steps: 1000
  same_initial_states: false # true: episode i of every policy of every evaluation starts from one seeded state (the
                             # like-for-like protocol, docs/results.md); false: the evaluation env's own sequence
  batched: true              # with same_initial_states: each policy's episodes run side by side (one env copy per
                             # episode, torchrl's SerialEnv; greedy returns equal up to float rounding); false: one
                             # after another on the evaluation env
  stochastic_modules: false  # also every module alone with its stochastic policy (eval/<module>/return_stochastic),
                             # the counterpart of the stochastic mixture; doubles the modules' evaluation time
  video: false               # a video of the first episode of every evaluation of the mixture (greedy), with the
                             # module acting at each step: run_dir/videos/mixture_<frame>.mp4, also sent to the
                             # logger (needs an OpenGL backend: MUJOCO_GL=egl or osmesa headless; docs/recipes.md)
  video_modules: false       # also a video of every module acting alone: run_dir/videos/<module>_<frame>.mp4
  video_width: 256           # fixed frame size in pixels (even): an MP4 of a 1,000-step episode is ~0.1-0.3 MB
  video_height: 192
  video_frame_skip: 2        # render every k-th step: 501 frames for a 1,000-step episode
  video_fps: null            # null: real time (one frame per video_frame_skip control steps)

checkpoint:
  every_frames: 2000         # periodic checkpoint (modules, optimisers, buffer, counters)

logger:
  backend: csv               # csv | tensorboard | wandb (W&B offline: WANDB_MODE=offline); whichever it is, every
                             # scalar is also written as CSV to run_dir/logs/scalars/, which the figures read
  progress: true             # tqdm progress bar

mass_change:                 # section 4.2: scale one body's mass at a frame
  frame: null                # null: never
  body: torso
  scale: 3.0

threads: 1                   # torch intra-op threads: 1 for runs side by side, one per core; all the cores for one
                             # run alone (2 threads: updates 1.4x faster, env steps unchanged; docs/results.md, section 5)
device: cpu                  # networks, replay storage and updates: cpu | cuda | cuda:<index> (envs stay on the CPU)
compile: false               # torch.compile every module's loss and the BC sampling (a few minutes
                             # of compilation first, then ~1.4x faster updates: docs/results.md)

hydra:
  run:
    dir: ${run_dir}
  sweep:                     # -m (multirun): every run of a sweep goes to <dir>/<subdir>, its run_dir (docs/scale.md);
    dir: runs/sweep          # a fixed folder, so rerunning the sweep resumes each run and finishes only what is missing
    subdir: ${experiment.name}_${env.task}_${env.backend}_s${seed}
  output_subdir: hydra
  job:
    chdir: false
  callbacks:
    preflight:               # checks the overrides and the resume before hydra writes run_dir/hydra and train.log
      _target_: crail_torchrl.recipe.sweeps.Preflight   # (a multirun: the shared overrides before the sweep starts, each run's at its start)
