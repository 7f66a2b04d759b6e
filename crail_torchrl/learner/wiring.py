"""A mixture of losses' policies: its V_i from each loss (Eq. 2); the losses' BC targets are drawn from it (Eq. 5)."""
from __future__ import annotations

from typing import Mapping, Sequence

from torchrl.objectives import LossModule

from crail_torchrl.modules import MixtureActor
from crail_torchrl.objectives import ArbiterLoss

__all__ = ["make_mixture"]


def make_mixture(
    losses: Mapping[str, LossModule] | Sequence[LossModule], *, beta: float = 1.0, mode: str = "stepwise",
    arbiter: ArbiterLoss | None = None, hold_steps: int = 1,
) -> MixtureActor:
    """The mixture pi_bar of the losses' policies.

    The mixture reads V_i from each loss (``loss.state_value_network()``: the
    parameters the loss trains). The losses' BC targets are actions of the
    mixture at replay states: draw them once per batch with
    ``add_bc_targets(batch, mixture.as_stepwise(), keys=loss.tensor_keys)``
    (the stepwise view, whatever the mixture's mode: Eq. 5 and 16 use pi_bar
    at each state) and give the same batch to every loss, as
    :class:`~crail_torchrl.learner.CRAIL` does.

    Args:
        losses: name -> loss, or a sequence of losses (named ``module_<i>``):
            ``SACBCLoss``, ``DDPGBCLoss``, ``ISReinforceLoss`` (a fixed
            controller's too), in mixture order.

    Keyword Args:
        beta (float): the inverse temperature of Eq. 2, >= 0. Defaults to 1.
        mode (str): ``"stepwise"`` (Alg. 1) or ``"episodic"`` (Alg. 2).
        hold_steps (int): stepwise only: a selected loss's actor acts for this many steps before the
            next selection. Defaults to 1 (every step, Alg. 1).
        arbiter (ArbiterLoss, optional): the source of Eq. 2's values (``mixing_source="arbiter"``):
            one critic scoring every loss's actor, built over the same actors in the same order
            and trained by you beside the losses (with a ``SoftUpdate``). ``None``: each loss's
            own V_i, the paper's Eq. 2.

    Examples:
        >>> from torchrl.data import Bounded
        >>> from crail_torchrl.learner import make_mixture
        >>> from crail_torchrl.modules import make_actor, make_critic
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from crail_torchrl.objectives import DDPGBCLoss, SACBCLoss, add_bc_targets
        >>> spec = Bounded(-1.0, 1.0, (2,))
        >>> sac = SACBCLoss(make_actor("RBF", "stochastic", 3, spec), make_critic("RBF", "Q", 3, 2),
        ...                 make_critic("RBF", "V", 3), bc_coef=0.1)
        >>> dpg = DDPGBCLoss(make_actor("RBF", "deterministic", 3, spec), make_critic("RBF", "Q", 3, 2), bc_coef=0.1)
        >>> mixture = make_mixture({"sac": sac, "dpg": dpg}, beta=0.05)
        >>> batch = TensorDict({"observation": torch.randn(8, 3), "action": spec.rand((8,)),
        ...     "next": {"observation": torch.randn(8, 3), "reward": torch.randn(8, 1),
        ...              "done": torch.zeros(8, 1, dtype=torch.bool), "terminated": torch.zeros(8, 1, dtype=torch.bool)}}, [8])
        >>> batch = add_bc_targets(batch, mixture.as_stepwise(), keys=sac.tensor_keys)  # one draw for both losses
        >>> total = sum(v for loss in (sac, dpg) for k, v in loss(batch).items() if k.startswith("loss_"))
        >>> mixture.names, batch["bc_action"].shape
        (['sac', 'dpg'], torch.Size([8, 2]))
    """
    if isinstance(losses, Mapping):
        names, losses = list(losses), list(losses.values())
    else:
        losses = list(losses)
        names = [f"module_{i}" for i in range(len(losses))]
    for name, loss in zip(names, losses):
        if not (hasattr(loss, "actor_network") and hasattr(loss, "state_value_network")):
            raise TypeError(
                f"make_mixture: loss {name!r} ({type(loss).__name__}) has no actor_network and state_value_network(); "
                f"valid losses: SACBCLoss, DDPGBCLoss, ISReinforceLoss."
            )
    actors = [loss.actor_network for loss in losses]
    if arbiter is not None and (len(arbiter.actors) != len(actors) or any(a is not b for a, b in zip(arbiter.actors, actors))):
        raise ValueError(f"make_mixture: the arbiter scores {len(arbiter.actors)} actors that are not the actors of the "
                         f"losses {names}, in that order; build it with [loss.actor_network for loss in losses].")
    mixture = MixtureActor(
        actors, [loss.state_value_network() for loss in losses], beta=beta, mode=mode, names=names, scorer=arbiter,
        hold_steps=hold_steps,
    )
    return mixture
