"""REINFORCE with importance sampling and behaviour cloning (paper Alg. 3, Eq. 3 to 7)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from crail_torchrl.objectives.bc import BehaviourCloningMixin, actor_log_density_and_params
from crail_torchrl.utils import check_coef
from crail_torchrl.objectives.state_value import LossStateValue, direct_output

__all__ = ["ISReinforceLoss", "WEIGHTINGS", "BASELINES"]

WEIGHTINGS = ("multiple", "truncated", "self_normalized")
BASELINES = ("mean", "value", "none")


class ISReinforceLoss(BehaviourCloningMixin, LossModule):
    r"""Off-policy REINFORCE on sequences ``h`` of length T, with a BC term.

    For a batch of sequences ``[B, T]`` with stored behaviour log-densities
    ``log pi_bar(u_t|x_t)`` (``tensor_keys.behaviour_log_prob``):

    - **Ratio** (Eq. 4), in log space:
      ``log rho(h) = sum_t log pi_i(u_t|x_t) - log pi_bar(u_t|x_t)``.
      With the mixture in the denominator (multiple importance sampling)
      every factor is at most ``1 / alpha_i``.
    - **Weights** ``w(h)`` (``weighting=``):

      - ``"multiple"`` (CRAIL): ``w = rho``, with ``log rho`` clamped at
        ``max_log_ratio`` so it stays finite.
      - ``"truncated"`` (original CLIS): ``w = min(rho, C)``, ``C = truncation``;
        store log pi_selected as the behaviour log-prob to get CLIS's ratio.
      - ``"self_normalized"`` (stabilising): ``w = B * rho / sum_h rho``,
        a softmax of ``log rho`` over the batch; its mean is 1 and it is
        finite for any log-densities, at the price of a small bias.
    - ``loss_actor`` (Eq. 3): ``-mean_h w(h) (R(h) - b) sum_t log pi_i(u_t|x_t)``
      with ``R(h) = sum_t gamma^t r_t`` and ``w`` detached; its gradient is
      minus Eq. 3 averaged over the batch.
    - **Baseline** ``b`` (``baseline=``): ``"mean"`` the weighted mean
      return of the batch ``sum w R / sum w``, ``"value"`` the module's own
      ``V_i(x_0)``, or ``"none"``.
    - ``loss_value`` (Eq. 7): ``1/2 mean_{k,t} (V_i(x_t^k) - Y_t^k)^2`` with
      ``Y_t = w_t G_t``, ``G_t = sum_{t'>=t} gamma^{t'-t} r_t'`` and ``w_t``
      the chosen weighting applied to ``rho_{t:T} = prod_{t'>=t} rho_t'``.
    - ``loss_bc``: ``bc_coef * KL(pi_bar || pi_i)`` at the sequences' states
      (Eq. 5); ``loss_actor + loss_bc`` is minus Eq. 6.

    A sequence that ends (``("next", "done")``) before step T is masked
    after its end. With ``bc_coef=0`` this is REINFORCE with importance
    sampling (Eq. 6 with eta = 0).

    Args:
        actor_network: a stochastic actor with ``dist_params`` or ``get_dist``.
        value_network: the state-value network V_i.

    Keyword Args:
        gamma (float): discount. Defaults to 0.99.
        weighting (str): ``"multiple"``, ``"truncated"`` or ``"self_normalized"``.
            Defaults to ``"multiple"``.
        truncation (float): C for ``"truncated"``. Defaults to 10.
        max_log_ratio (float): clamp of ``log rho`` for ``"multiple"``. Defaults to 30.
        baseline (str): ``"mean"``, ``"value"`` or ``"none"``. Defaults to ``"mean"``.
        bc_coef (float): eta >= 0. Defaults to 0.
        behaviour_policy (TensorDictModuleBase, optional): where BC targets are sampled.
        bc_num_samples (int): behaviour actions per state. Defaults to 1.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from crail_torchrl.modules import make_actor, make_critic
        >>> from crail_torchrl.objectives import ISReinforceLoss
        >>> spec = Bounded(-1.0, 1.0, (2,))
        >>> loss = ISReinforceLoss(make_actor("BASE", "stochastic", 3, spec), make_critic("BASE", "V", 3),
        ...                        weighting="self_normalized")
        >>> B, T = 4, 5
        >>> data = TensorDict({
        ...     "observation": torch.randn(B, T, 3), "action": spec.rand((B, T)),
        ...     "action_log_prob": torch.randn(B, T),
        ...     ("next", "reward"): torch.randn(B, T, 1),
        ...     ("next", "done"): torch.zeros(B, T, 1, dtype=torch.bool)}, [B, T])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_bc', 'loss_value']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys.

        Attributes:
            action (NestedKey): the stored action. Defaults to ``"action"``.
            behaviour_log_prob (NestedKey): log pi_bar(u|x) stored at
                collection time. Defaults to ``"action_log_prob"``.
            value (NestedKey): the output of the value network. Defaults to ``"state_value"``.
            reward (NestedKey): read under ``"next"``. Defaults to ``"reward"``.
            done (NestedKey): read under ``"next"``. Defaults to ``"done"``.
            bc_action (NestedKey): precomputed BC targets. Defaults to ``"bc_action"``.
            bc_log_prob (NestedKey): their log-probs. Defaults to ``"bc_action_log_prob"``.
        """

        action: NestedKey = "action"
        behaviour_log_prob: NestedKey = "action_log_prob"
        value: NestedKey = "state_value"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        bc_action: NestedKey = "bc_action"
        bc_log_prob: NestedKey = "bc_action_log_prob"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = [
        "loss_actor", "loss_value", "loss_bc", "bc_kl", "bc_cross_entropy",
        "log_rho_mean", "log_rho_max", "rho_ess", "return_mean", "baseline",
    ]

    actor_network: TensorDictModule
    actor_network_params: TensorDict
    target_actor_network_params: TensorDict
    value_network: TensorDictModule
    value_network_params: TensorDict
    target_value_network_params: TensorDict

    def __init__(
        self,
        actor_network: TensorDictModule,
        value_network: TensorDictModule,
        *,
        gamma: float = 0.99,
        weighting: str = "multiple",
        truncation: float = 10.0,
        max_log_ratio: float = 30.0,
        baseline: str = "mean",
        bc_coef: float = 0.0,
        behaviour_policy: TensorDictModuleBase | None = None,
        bc_num_samples: int = 1,
    ):
        super().__init__()
        if weighting not in WEIGHTINGS:
            raise ValueError(f"Unknown weighting {weighting!r}; valid weightings: {list(WEIGHTINGS)}.")
        if baseline not in BASELINES:
            raise ValueError(f"Unknown baseline {baseline!r}; valid baselines: {list(BASELINES)}.")
        if not 0 <= gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}.")
        if not truncation > 0:
            raise ValueError(f"truncation (C) must be > 0, got {truncation!r}.")
        self.convert_to_functional(actor_network, "actor_network")
        self.convert_to_functional(value_network, "value_network")
        self.__dict__["_caller_value_network"] = value_network  # for direct_output, not registered
        self.gamma = float(gamma)
        self.weighting = weighting
        self.log_truncation = math.log(truncation)
        self.max_log_ratio = check_coef("max_log_ratio", max_log_ratio)
        self.baseline = baseline
        self._init_bc(bc_coef, behaviour_policy, bc_num_samples)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def _weights(self, log_rho: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Importance weights from log-ratios, normalized over the batch dim 0 if asked."""
        if self.weighting == "multiple":
            return log_rho.clamp(max=self.max_log_ratio).exp()
        if self.weighting == "truncated":
            return log_rho.clamp(max=self.log_truncation).exp()
        if mask is None:
            return torch.softmax(log_rho, dim=0) * log_rho.shape[0]
        w = torch.softmax(log_rho.masked_fill(~mask, -math.inf), dim=0) * mask.sum(0)
        return torch.where(mask, w, torch.zeros_like(w))  # all-masked columns: 0, not nan

    def _discount_matrix(self, T: int, like: torch.Tensor) -> torch.Tensor:
        """``M[t, t'] = gamma^(t' - t)`` for ``t' >= t``, else 0: ``G = r @ M.T``."""
        idx = torch.arange(T, device=like.device)
        lag = idx[None, :] - idx[:, None]
        powers = torch.tensor(self.gamma, dtype=like.dtype, device=like.device) ** lag.clamp_min(0)
        return torch.where(lag >= 0, powers, torch.zeros_like(powers))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.ndim != 2:
            raise ValueError(
                f"ISReinforceLoss takes batches of sequences [B, T], got batch_size={tuple(tensordict.batch_size)}."
            )
        keys = self.tensor_keys
        B, T = tensordict.shape
        reward = tensordict.get(("next", keys.reward)).reshape(B, T)
        done = tensordict.get(("next", keys.done)).reshape(B, T)
        # valid[t]: step t belongs to the sequence's first episode
        valid = torch.ones_like(done)
        valid[:, 1:] = (~done[:, :-1]).cumprod(-1).bool()
        maskf = valid.to(reward.dtype)
        discount = self.gamma ** torch.arange(T, dtype=reward.dtype, device=reward.device)

        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            # (loc, scale) are shared with the BC term: one policy forward and backward, not two
            log_pi, dist_params = actor_log_density_and_params(self.actor_network, tensordict, tensordict.get(keys.action))
        log_pi = log_pi.reshape(B, T)
        log_step_ratio = (log_pi.detach() - tensordict.get(keys.behaviour_log_prob).reshape(B, T)) * maskf

        # Eq. 3-4: sequence-level ratio and return
        log_rho = log_step_ratio.sum(-1)
        returns = (discount * reward * maskf).sum(-1)
        w = self._weights(log_rho)
        with torch.no_grad():
            if self.baseline == "mean":
                b = (w * returns).sum() / w.sum().clamp_min(1e-12)
            elif self.baseline == "value":
                b = self.state_value(tensordict[:, 0]).reshape(B)
            else:
                b = torch.zeros((), dtype=reward.dtype)
        loss_actor = -(w * (returns - b) * (log_pi * maskf).sum(-1)).mean()

        # Eq. 7: per-step targets Y_t = w(rho_{t:T}) * G_t
        log_rho_to_go = log_step_ratio.flip(-1).cumsum(-1).flip(-1)
        reward_to_go = (reward * maskf) @ self._discount_matrix(T, reward).T
        w_t = self._weights(log_rho_to_go, valid)
        target = (w_t * reward_to_go).detach()
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            td_v = self.value_network(tensordict.select(*self.value_network.in_keys, strict=False))
        pred = td_v.get(keys.value).reshape(B, T)
        loss_value = 0.5 * ((pred - target).pow(2) * maskf).sum() / maskf.sum()

        with torch.no_grad():
            ess = w.sum().pow(2) / w.pow(2).sum().clamp_min(1e-30) / B
        out = {
            "loss_actor": loss_actor,
            "loss_value": loss_value,
            "log_rho_mean": log_rho.mean(),
            "log_rho_max": log_rho.max(),
            "rho_ess": ess,
            "return_mean": returns.mean(),
            "baseline": b.mean() if b.ndim else b,
        }
        return self.add_bc_term(TensorDict(out, batch_size=[]), tensordict.reshape(-1), dist_params)

    @torch.no_grad()
    def state_value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """V_i(x) with the parameters being trained, shape ``[*batch, 1]``."""
        value = direct_output(self.__dict__["_caller_value_network"], self.value_network_params, tensordict)
        if value is not None:
            return value
        td = tensordict.select(*self.value_network.in_keys, strict=False)
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            return self.value_network(td).get(self.tensor_keys.value)

    def state_value_network(self) -> LossStateValue:
        """A TensorDict module writing ``"state_value"`` = :meth:`state_value`, for the mixture."""
        return LossStateValue(self, self.value_network.in_keys, self.tensor_keys.value)
