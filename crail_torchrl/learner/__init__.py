"""The CRAIL learner: modules, their mixture, and the update of all of them from one buffer (in the training
loop, or asynchronously: :class:`AsyncLearners`)."""
from crail_torchrl.learner.acting import ActingPolicy
from crail_torchrl.learner.async_learners import VERSION_KEY, AsyncLearners, LearnerError
from crail_torchrl.learner.calibration import calibrate_values, returns_to_go, tail_horizon
from crail_torchrl.learner.buffers import (SEQUENCE_SAMPLERS, CheckedReplayBuffer, make_replay_buffers, make_window_buffer,
                                          sample_sequences)
from crail_torchrl.learner.crail import (
    ARBITER_DEFAULTS, CRAIL, DEFAULT_LR, FIXED_VALUES, MIXING_SOURCES, PAPER_MODULES, grad_clips, module_name, parse_module, step_size,
    step_sizes,
)
from crail_torchrl.learner.module_factory import META_PARAMETERS, ModuleFactory
from crail_torchrl.learner.module_schedule import ModuleChange, ModuleSchedule
from crail_torchrl.learner.module import ALGORITHMS, LearningModule, NonFiniteLossError
from crail_torchrl.learner.window_sampler import EpisodeWindowSampler
from crail_torchrl.learner.wiring import make_mixture

__all__ = [
    "ALGORITHMS",
    "ARBITER_DEFAULTS",
    "ActingPolicy",
    "AsyncLearners",
    "CRAIL",
    "CheckedReplayBuffer",
    "DEFAULT_LR",
    "EpisodeWindowSampler",
    "FIXED_VALUES",
    "LearnerError",
    "LearningModule",
    "META_PARAMETERS",
    "MIXING_SOURCES",
    "ModuleChange",
    "ModuleFactory",
    "ModuleSchedule",
    "NonFiniteLossError",
    "PAPER_MODULES",
    "SEQUENCE_SAMPLERS",
    "VERSION_KEY",
    "calibrate_values",
    "grad_clips",
    "make_mixture",
    "make_replay_buffers",
    "make_window_buffer",
    "module_name",
    "parse_module",
    "returns_to_go",
    "sample_sequences",
    "step_size",
    "step_sizes",
    "tail_horizon",
]
