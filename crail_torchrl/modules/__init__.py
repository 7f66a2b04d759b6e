"""Actors, critics and their densities; fixed controllers (the CPG); the mixture behaviour policy."""
from crail_torchrl.modules.actors import (
    DeterministicActor,
    GlobalLogStdGaussian,
    StateDependentActor,
    StochasticActor,
    check_action_spec,
)
from crail_torchrl.modules.critics import ActionValueCritic, StateValueCritic
from crail_torchrl.modules.densities import ACTION_EPS, squashed_normal_log_prob, squashed_normal_sample
from crail_torchrl.modules.cpg import HopfCPG
from crail_torchrl.modules.factory import ACTOR_KINDS, make_actor, make_critic
from crail_torchrl.modules.cpg_params import halfcheetah_cpg
from crail_torchrl.modules.fixed import FixedPolicy
from crail_torchrl.modules.mixture import MODES, MixtureActor
from crail_torchrl.modules.uniform import UniformRandomPolicy

__all__ = [
    "ACTION_EPS",
    "ACTOR_KINDS",
    "ActionValueCritic",
    "DeterministicActor",
    "FixedPolicy",
    "GlobalLogStdGaussian",
    "HopfCPG",
    "MODES",
    "MixtureActor",
    "StateDependentActor",
    "StateValueCritic",
    "StochasticActor",
    "UniformRandomPolicy",
    "check_action_spec",
    "halfcheetah_cpg",
    "make_actor",
    "make_critic",
    "squashed_normal_log_prob",
    "squashed_normal_sample",
]
