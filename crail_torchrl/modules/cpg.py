"""A central pattern generator (CPG) built on a Hopf oscillator.

The paper's fixed controller for HalfCheetah (section 4.3) is a CPG made of
"the modified Hopf oscillator (Uchibe and Doya, 2014)". We implement the
standard Hopf oscillator in polar form, one oscillator shared by all joints
with a phase offset per joint (see ``docs/cpg.md``):

.. math::

    \\dot r = \\gamma (\\mu - r^2) r, \\qquad \\dot\\theta = \\omega = 2 \\pi f,

    a_k = \\operatorname{clip}(A_k\\, r \\cos(\\theta + \\phi_k) + o_k, -1, 1).

The oscillator state lives in the tensordict, not in the module, like the
hidden state of torchrl's ``LSTMModule``: the input state is read from
``"cpg_state"`` and the next state is written to ``("next", "cpg_state")``.
Where ``"is_init"`` is ``True`` the state is replaced by the initial state
before the action is computed. Add :meth:`HopfCPG.make_tensordict_primer` to
the env so that ``env.rollout`` and a ``Collector`` carry the state across
steps.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Unbounded

if TYPE_CHECKING:
    from torchrl.envs.transforms import TensorDictPrimer

__all__ = ["HopfCPG"]


def _as_vector(name: str, value: Sequence[float] | torch.Tensor, size: int | None = None) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=torch.float32).flatten()
    if t.numel() == 0:
        raise ValueError(f"{name} must have at least one entry, got {value!r}.")
    if size is not None and t.numel() != size:
        raise ValueError(f"{name} must have {size} entries (one per joint), got {t.numel()}: {value!r}.")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite, got {value!r}.")
    return t


class HopfCPG(TensorDictModuleBase):
    """An open-loop CPG: one Hopf oscillator, a phase offset per joint.

    The oscillator state ``s = (x, y) = r (cos theta, sin theta)`` is read
    from ``tensordict[state_key]`` (shape ``[*batch, 2]``); where
    ``tensordict["is_init"]`` is ``True`` it is first replaced by the initial
    state ``(init_radius, 0)``. The module then writes

    - ``out_key`` (default ``"action"``): ``a_k = clip(A_k r cos(theta + phi_k) + o_k, -1, 1)``,
      computed from the (reset) input state;
    - ``("next", state_key)``: the state one control step ``dt`` later.

    The step is the exact flow of the polar equations over ``dt`` (not an
    Euler step), so it is stable for any ``gamma`` and ``dt``:

    .. math::

        r' = \\sqrt{\\frac{\\mu r^2}{r^2 + (\\mu - r^2) e^{-2 \\gamma \\mu\\, dt}}},
        \\qquad \\theta' = \\theta + 2 \\pi f\\, dt.

    The controller is open-loop: it ignores the observation. It has no
    trainable parameters (all its constants are buffers). Its action depends
    only on the tensordict entries ``state_key`` and ``"is_init"``, so it can
    be re-evaluated at stored replay states.

    Args:
        amplitude (sequence of float): ``A_k``, one per joint (this sets the
            action dimension).
        phase (sequence of float): ``phi_k`` in radians, one per joint.
        offset (sequence of float, optional): ``o_k``, one per joint.
            Defaults to zeros.

    Keyword Args:
        frequency (float): oscillation frequency ``f`` in Hz (``omega = 2 pi f``). Must be > 0.
        dt (float): the env's control time step in seconds (HalfCheetah-v5:
            0.05, dm_control cheetah: 0.01). Must be > 0.
        gamma (float): convergence rate of the radius to the limit cycle, in
            1/s. Defaults to 5.0. Must be > 0.
        mu (float): squared radius of the limit cycle. Defaults to 1.0. Must be > 0.
        init_radius (float, optional): radius of the initial state
            ``(init_radius, 0)``. Defaults to ``sqrt(mu)`` (start on the limit
            cycle at phase 0). Must be >= 0.
        state_key (NestedKey): where the oscillator state lives. Defaults to ``"cpg_state"``.
        out_key (NestedKey): where the action is written. Defaults to ``"action"``.
        is_init_key (NestedKey): the episode-start marker written by
            ``InitTracker``. Defaults to ``"is_init"``.

    Examples:
        >>> import math, torch
        >>> from tensordict import TensorDict
        >>> from crail_torchrl.modules.cpg import HopfCPG
        >>> cpg = HopfCPG([1.0, 0.5], [0.0, math.pi / 3], frequency=1.0, dt=0.05)
        >>> td = TensorDict({"cpg_state": torch.zeros(3, 2), "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3])
        >>> td = cpg(td)
        >>> td["action"][0]  # the initial state is (1, 0): a_k = A_k cos(phi_k)
        tensor([1.0000, 0.2500])
        >>> torch.allclose(td["next", "cpg_state"][0], torch.tensor([math.cos(0.1 * math.pi), math.sin(0.1 * math.pi)]))
        True
        >>> primer = cpg.make_tensordict_primer()  # add it to the env: env.append_transform(primer)
    """

    def __init__(
        self,
        amplitude: Sequence[float],
        phase: Sequence[float],
        offset: Sequence[float] | None = None,
        *,
        frequency: float,
        dt: float,
        gamma: float = 5.0,
        mu: float = 1.0,
        init_radius: float | None = None,
        state_key: NestedKey = "cpg_state",
        out_key: NestedKey = "action",
        is_init_key: NestedKey = "is_init",
    ):
        super().__init__()
        amplitudes = _as_vector("amplitude", amplitude)
        dim = amplitudes.numel()
        phases = _as_vector("phase", phase, dim)
        offsets = torch.zeros(dim) if offset is None else _as_vector("offset", offset, dim)
        for name, value in (("frequency", frequency), ("dt", dt), ("gamma", gamma), ("mu", mu)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}.")
        if init_radius is None:
            init_radius = math.sqrt(mu)
        if not (isinstance(init_radius, (int, float)) and math.isfinite(init_radius) and init_radius >= 0):
            raise ValueError(f"init_radius must be a finite number >= 0, got {init_radius!r}.")
        if isinstance(state_key, tuple) and state_key[0] == "next":
            raise ValueError(f"state_key must not be under 'next' (the next state goes there), got {state_key!r}.")
        self.register_buffer("amplitude", amplitudes)
        self.register_buffer("phase", phases)
        self.register_buffer("offset", offsets)
        self.register_buffer("init_state", torch.tensor([float(init_radius), 0.0]))
        self.frequency = float(frequency)
        self.dt = float(dt)
        self.gamma = float(gamma)
        self.mu = float(mu)
        self.init_radius = float(init_radius)
        self.state_key = state_key
        self.out_key = out_key
        self.is_init_key = is_init_key
        next_key = ("next", *state_key) if isinstance(state_key, tuple) else ("next", state_key)
        self.in_keys = [state_key, is_init_key]
        self.out_keys = [out_key, next_key]

    @property
    def action_dim(self) -> int:
        """The number of joints driven (the length of ``amplitude``)."""
        return self.amplitude.numel()

    @property
    def omega(self) -> float:
        """The angular frequency ``2 pi f`` in rad/s."""
        return 2 * math.pi * self.frequency

    def extra_repr(self) -> str:
        return (
            f"action_dim={self.action_dim}, frequency={self.frequency}, dt={self.dt}, gamma={self.gamma}, "
            f"mu={self.mu}, init_radius={self.init_radius}, state_key={self.state_key!r}"
        )

    # -- the three pure pieces -------------------------------------------------
    def current_state(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The input state ``[*batch, 2]``: ``tensordict[state_key]``, reset to the initial state where ``is_init``."""
        state = tensordict.get(self.state_key, None)
        if state is None:
            raise KeyError(
                f"HopfCPG: the oscillator state {self.state_key!r} is not in the tensordict. Add "
                f"cpg.make_tensordict_primer() to the env (env.append_transform(...)) so that it is carried "
                f"across steps."
            )
        is_init = tensordict.get(self.is_init_key, None)
        if is_init is None:
            raise KeyError(
                f"HopfCPG: {self.is_init_key!r} is not in the tensordict; add torchrl's InitTracker to the env "
                f"(crail_torchrl.envs.make_env does)."
            )
        if state.shape[-1] != 2:
            raise ValueError(f"HopfCPG: {self.state_key!r} must have a last dim of 2 (x, y), got shape {tuple(state.shape)}.")
        init = self.init_state.to(state.dtype)
        return torch.where(is_init.reshape(*state.shape[:-1], 1).bool(), init, state)

    def output(self, state: torch.Tensor) -> torch.Tensor:
        """The action ``clip(A r cos(theta + phi) + o, -1, 1)`` at ``state`` ``[*batch, 2]``, shape ``[*batch, d]``."""
        x, y = state[..., :1], state[..., 1:]
        # r cos(theta + phi) = x cos(phi) - y sin(phi)
        osc = x * torch.cos(self.phase) - y * torch.sin(self.phase)
        return (self.amplitude * osc + self.offset).clamp(-1.0, 1.0)

    def step_state(self, state: torch.Tensor) -> torch.Tensor:
        """The state one control step ``dt`` after ``state`` (exact flow of the polar equations)."""
        r2 = state.pow(2).sum(-1, keepdim=True)
        decay = math.exp(-2 * self.gamma * self.mu * self.dt)
        new_r2 = self.mu * r2 / (r2 + (self.mu - r2) * decay)
        # radial factor r'/r (the origin is a fixed point: keep it there)
        factor = torch.where(r2 > 0, (new_r2 / r2.clamp_min(1e-30)).sqrt(), torch.zeros_like(r2))
        c, s = math.cos(self.omega * self.dt), math.sin(self.omega * self.dt)
        x, y = state[..., :1], state[..., 1:]
        return factor * torch.cat([c * x - s * y, s * x + c * y], -1)

    # -- tensordict interface ---------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = self.current_state(tensordict)
        tensordict.set(self.out_key, self.output(state))
        tensordict.set(self.out_keys[1], self.step_state(state))
        return tensordict

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """A ``TensorDictPrimer`` that puts the initial oscillator state in the tensordict at every reset.

        Append it to the env (``env.append_transform(cpg.make_tensordict_primer())``)
        after ``InitTracker``, so that ``env.rollout`` and ``Collector`` carry
        ``state_key`` from ``("next", state_key)`` to the root at every step
        (``step_mdp`` keeps only keys the env's specs declare). The module
        resets the state where ``is_init`` is ``True`` anyway, so the primer's
        value only matters for readability of the stored data.
        """
        from torchrl.envs.transforms import TensorDictPrimer

        init = self.init_state.detach().clone()
        return TensorDictPrimer(
            {self.state_key: Unbounded(shape=(2,), dtype=torch.float32)},
            default_value={self.state_key: lambda: init.clone()},
            expand_specs=True,
        )
