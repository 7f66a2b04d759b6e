"""One CRAIL learning module: its actor, its loss, its optimiser and its target updater."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives import LossModule, SoftUpdate

from crail_torchrl.compat import own_code

__all__ = ["ALGORITHMS", "LearningModule", "NonFiniteLossError", "compile_per_instance"]

# algorithm -> which view of the replay data it trains on
ALGORITHMS = {"sac": "transitions", "sac2": "transitions", "dpg": "transitions", "reinforce": "sequences", "fixed": "sequences",
              "arbiter": "transitions"}  # the arbiter: the one critic that scores every module (ArbiterLoss)


def compile_per_instance(method: Any) -> Callable[..., Any]:
    """``torch.compile`` of a bound method, with a compile cache of its own.

    ``torch.compile`` caches by code object, which all instances share: six
    modules would recompile one another's graphs and reach dynamo's recompile
    limit (8), after which it silently runs eagerly. A copy of the code object
    gives each instance its own cache.
    """
    return torch.compile(own_code(method))


class NonFiniteLossError(FloatingPointError):
    """A loss term of a module is NaN or infinite; raised before any parameter changes."""

    def __init__(self, module: str, term: str, value: torch.Tensor) -> None:
        self.module, self.term = module, term
        super().__init__(
            f"module {module!r}: {term} = {value.item() if value.numel() == 1 else value} is not finite; "
            f"training stopped before its parameters were updated."
        )


@dataclass(eq=False)
class LearningModule:
    """A CRAIL module that can be updated on its own (no lockstep with the others).

    Args:
        name (str): unique name, e.g. ``"sac_nn"``.
        algorithm (str): ``"sac"`` (the paper's), ``"sac2"`` (modern SAC), ``"dpg"``, ``"reinforce"``, ``"fixed"``,
            or ``"arbiter"`` (the critic behind the mixing values, not a mixture component).
        actor: the module's policy (``dist_params``/``log_density``).
        loss (LossModule): ``SACBCLoss``, ``DDPGBCLoss`` or ``ISReinforceLoss``
            (a fixed controller uses ``ISReinforceLoss`` for its V only).
        optimizer (torch.optim.Optimizer): over ``loss.parameters()``.
        target_updater (SoftUpdate, optional): stepped after every update.
        max_grad_norm (float, optional): clips the norm of the module's whole
            gradient; the update's output then holds ``grad_norm`` (before
            clipping) and ``grad_clipped`` (1 if it was clipped). Defaults to ``None``.
        compile (bool): run the loss's forward (and so its backward) through
            ``torch.compile``. The first update compiles (tens of seconds on
            a CPU); later ones are faster (``docs/results.md``). The
            optimiser step, the finiteness check and the target update stay
            eager. Defaults to ``False``.
    """

    name: str
    algorithm: str
    actor: torch.nn.Module
    loss: LossModule
    optimizer: torch.optim.Optimizer
    target_updater: SoftUpdate | None = None
    max_grad_norm: float | None = None
    compile: bool = False
    num_updates: int = field(default=0)

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"Unknown algorithm {self.algorithm!r}; valid algorithms: {list(ALGORITHMS)}.")
        self._losses = compile_per_instance(self._loss_terms) if self.compile else self._loss_terms

    def __getstate__(self) -> dict[str, Any]:
        """Pickles without the compiled loss (a compiled function does not pickle); unpickling compiles it again."""
        return {k: v for k, v in self.__dict__.items() if k != "_losses"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._losses = compile_per_instance(self._loss_terms) if self.compile else self._loss_terms

    @property
    def data(self) -> str:
        """``"transitions"`` (SAC, SAC2, DPG) or ``"sequences"`` (REINFORCE, fixed controllers)."""
        return ALGORITHMS[self.algorithm]

    @property
    def value_network(self) -> TensorDictModuleBase:
        """The TensorDict module writing this module's V_i(x), read by the mixture (Eq. 2)."""
        return self.loss.state_value_network()

    def terms(self, out: TensorDictBase) -> list[str]:
        keys = [k for k in out.keys() if isinstance(k, str) and k.startswith("loss_")]
        if self.algorithm == "fixed":
            keys = [k for k in keys if k == "loss_value"]  # the policy is fixed: only V is trained
        return keys

    def _loss_terms(self, batch: TensorDictBase) -> tuple[TensorDictBase, torch.Tensor]:
        """The loss's output and the sum of the terms this module trains on (what ``compile`` compiles)."""
        out = self.loss(batch)
        terms = self.terms(out)
        total: torch.Tensor = out[terms[0]]
        for t in terms[1:]:  # left to right, as sum() adds them
            total = total + out[t]
        return out, total

    def update(self, batch: TensorDictBase) -> TensorDictBase:
        """One gradient step on ``batch``; returns the loss terms and diagnostics (detached).

        Raises:
            NonFiniteLossError: if a term is NaN or infinite; nothing is updated then.
        """
        out, total = self._losses(batch)  # our losses only read their batch
        for term in self.terms(out):
            if not torch.isfinite(out[term]).all():
                raise NonFiniteLossError(self.name, term, out[term].detach())
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        grad_norm, clip = None, self.max_grad_norm
        if clip is not None:  # the norm before clipping, logged with the fraction clipped
            grad_norm = torch.nn.utils.clip_grad_norm_(self.loss.parameters(), clip).detach()
        self.optimizer.step()
        if self.target_updater is not None:
            self.target_updater.step()
        self.num_updates += 1
        out = out.detach()
        if grad_norm is not None and clip is not None:
            out.set("grad_norm", grad_norm)
            out.set("grad_clipped", (grad_norm > clip).float())
        if self.algorithm == "fixed":
            out = out.exclude("loss_actor", "loss_bc")
        return out

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(), "num_updates": self.num_updates}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.num_updates = int(state["num_updates"])
