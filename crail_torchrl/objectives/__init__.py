"""The CRAIL losses: SAC, DPG and REINFORCE with importance sampling, each with behaviour cloning; the arbiter."""
from crail_torchrl.objectives.arbiter import ARBITER_BOOTSTRAPS, ARBITER_SCALES, ArbiterLoss
from crail_torchrl.objectives.bc import BehaviourCloningMixin, actor_log_density, check_coef
from crail_torchrl.objectives.bc_targets import BC_KEYS, add_bc_targets
from crail_torchrl.objectives.ddpg_bc import DDPGBCLoss
from crail_torchrl.objectives.is_reinforce import ISReinforceLoss
from crail_torchrl.objectives.sac_bc import SACBCLoss
from crail_torchrl.objectives.state_value import LossStateValue

__all__ = ["ARBITER_BOOTSTRAPS", "ARBITER_SCALES", "ArbiterLoss", "BC_KEYS", "BehaviourCloningMixin", "add_bc_targets",
           "DDPGBCLoss", "ISReinforceLoss", "LossStateValue", "SACBCLoss", "actor_log_density", "check_coef"]
