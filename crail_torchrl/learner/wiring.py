"""A mixture of losses' policies, wired both ways: V_i from each loss (Eq. 2), the BC target of each loss (Eq. 5)."""
from __future__ import annotations

from typing import Mapping, Sequence

from torchrl.objectives import LossModule

from crail_torchrl.modules import MixtureActor
from crail_torchrl.objectives import ArbiterLoss, BehaviourCloningMixin

__all__ = ["make_mixture"]


def make_mixture(
    losses: Mapping[str, LossModule] | Sequence[LossModule], *, beta: float = 1.0, mode: str = "stepwise",
    arbiter: ArbiterLoss | None = None,
) -> MixtureActor:
    """The mixture pi_bar of the losses' policies, set as the behaviour policy of every loss.

    The mixture reads V_i from each loss (``loss.state_value_network()``: the
    parameters the loss trains), and each loss samples its BC targets from the
    mixture: the two depend on each other. Build the losses first, with no
    behaviour policy, then call this; it sets ``loss.behaviour_policy =
    mixture.as_stepwise()`` on every loss with a BC term (replacing any set
    before). A loss built afterwards (a demonstrator's, say) takes the
    mixture the same way: ``behaviour_policy=mixture.as_stepwise()`` in its
    constructor, or by assignment.

    Args:
        losses: name -> loss, or a sequence of losses (named ``module_<i>``):
            ``SACBCLoss``, ``DDPGBCLoss``, ``ISReinforceLoss`` (a fixed
            controller's too), in mixture order.

    Keyword Args:
        beta (float): the inverse temperature of Eq. 2, >= 0. Defaults to 1.
        mode (str): ``"stepwise"`` (Alg. 1) or ``"episodic"`` (Alg. 2).
        arbiter (ArbiterLoss, optional): the source of Eq. 2's values (``mixing_source="arbiter"``):
            one critic scoring every loss's actor, built over the same actors in the same order
            and trained by you beside the losses (with a ``SoftUpdate``). ``None``: each loss's
            own V_i, the paper's Eq. 2.

    Examples:
        >>> from torchrl.data import Bounded
        >>> from crail_torchrl.learner import make_mixture
        >>> from crail_torchrl.modules import make_actor, make_critic
        >>> from crail_torchrl.objectives import DDPGBCLoss, SACBCLoss
        >>> spec = Bounded(-1.0, 1.0, (2,))
        >>> sac = SACBCLoss(make_actor("RBF", "stochastic", 3, spec), make_critic("RBF", "Q", 3, 2),
        ...                 make_critic("RBF", "V", 3), bc_coef=0.1)
        >>> dpg = DDPGBCLoss(make_actor("RBF", "deterministic", 3, spec), make_critic("RBF", "Q", 3, 2), bc_coef=0.1)
        >>> mixture = make_mixture({"sac": sac, "dpg": dpg}, beta=0.05)
        >>> sac.behaviour_policy is mixture, mixture.names
        (True, ['sac', 'dpg'])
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
    )
    target = mixture.as_stepwise()
    for loss in losses:
        if isinstance(loss, BehaviourCloningMixin):
            loss.set_behaviour_policy(target)
    return mixture
