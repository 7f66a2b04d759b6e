"""The CRAIL losses: SAC, DPG and REINFORCE with importance sampling, each with behaviour cloning."""
from crail_torchrl.objectives.bc import BehaviourCloningMixin, actor_log_density, check_coef
from crail_torchrl.objectives.ddpg_bc import DDPGBCLoss
from crail_torchrl.objectives.is_reinforce import ISReinforceLoss
from crail_torchrl.objectives.sac_bc import SACBCLoss
from crail_torchrl.objectives.state_value import LossStateValue

__all__ = ["BehaviourCloningMixin", "DDPGBCLoss", "ISReinforceLoss", "LossStateValue", "SACBCLoss", "actor_log_density", "check_coef"]
