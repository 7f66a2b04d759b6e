"""REINFORCE with importance sampling and behaviour cloning (paper Alg. 3, Eq. 3 to 7)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule, ValueEstimators

from crail_torchrl.objectives.bc import BehaviourCloningMixin, actor_log_density_and_params
from crail_torchrl.utils import check_coef
from crail_torchrl.objectives.calls import BoundNetworks, call, read
from crail_torchrl.objectives.inputs import CheckedInputs
from crail_torchrl.objectives.one_step import set_gamma
from crail_torchrl.objectives.state_value import LossStateValue

if TYPE_CHECKING:
    from typing_extensions import Self

__all__ = ["ISReinforceLoss", "WEIGHTINGS", "BASELINES"]

SEQUENCE_WEIGHTINGS = ("multiple", "truncated", "self_normalized")
PER_DECISION_WEIGHTINGS = tuple(f"per_decision_{w}" for w in SEQUENCE_WEIGHTINGS)
WEIGHTINGS = SEQUENCE_WEIGHTINGS + PER_DECISION_WEIGHTINGS
BASELINES = ("mean", "value", "none")
VALUE_LOSSES = ("target", "weighted", "self_normalized")


def self_normalized_weights(log_rho: torch.Tensor) -> torch.Tensor:
    """``K rho^k / sum_j rho^j`` over dim 0 (the K sequences), from log-ratios: a softmax, mean 1, finite."""
    return torch.softmax(log_rho, dim=0) * log_rho.shape[0]


def first_episode_steps(done: torch.Tensor) -> torch.Tensor:
    """``valid[k, t]``: step t of sequence k belongs to its first episode (``done`` ``[K, T]``, read under "next");
    the steps past the first done are masked."""
    valid = torch.ones_like(done)
    valid[:, 1:] = (~done[:, :-1]).cumprod(-1).bool()
    return valid


class ISReinforceLoss(BoundNetworks, CheckedInputs, BehaviourCloningMixin, LossModule):
    r"""Off-policy REINFORCE on sequences ``h`` of length T, with a BC term.

    For a batch of K sequences ``[K, T]`` with stored behaviour log-densities
    ``log pi_bar(u_t|x_t)`` (``tensor_keys.behaviour_log_prob``), steps
    counted from t = 0:

    - **Ratios** (Eq. 4), in log space: ``log rho_t = log pi_i(u_t|x_t) -
      log pi_bar(u_t|x_t)``; ``rho_{s:t} = prod_{s<=t'<=t} rho_t'`` and the
      sequence ratio ``rho(h) = rho_{0:T-1}``. With the mixture in the
      denominator (multiple importance sampling) every factor is at most
      ``1 / alpha_i``, but over T = 300 steps the product is routinely
      ``e^-300``: exactly 0 in float32.
    - **Weights** ``w(.)`` of a ratio (``weighting=``, the base name):

      - ``"multiple"`` (CRAIL): ``w = rho``, with ``log rho`` clamped at
        ``max_log_ratio`` so it stays finite.
      - ``"truncated"`` (original CLIS): ``w = min(rho, C)``, ``C = truncation``;
        store log pi_selected as the behaviour log-prob to get CLIS's ratio.
      - ``"self_normalized"``: ``w^k = K rho^k / sum_k rho^k``, a softmax of
        ``log rho`` over the K sequences (over those not yet ended, for a
        per-step weight); its mean is 1 and it is finite for any
        log-densities without a clamp, at the price of an O(1/K) bias.
    - **Sequence weighting** (the three names above, paper Eq. 3): one weight
      ``w(h) = w(rho(h))`` per sequence;
      ``loss_actor = -mean_h w(h) (R(h) - b) sum_t log pi_i(u_t|x_t)``
      with ``R(h) = sum_t gamma^t r_t``.
    - **Per-decision weighting** (``"per_decision_<base>"``, Precup, Sutton
      and Singh 2000): each reward is weighted by the ratio of its own prefix,
      ``w_{0:t'} = w(rho_{0:t'})``, so early rewards keep their signal when
      the whole product underflows;
      ``loss_actor = -mean_h sum_t log pi_i(u_t|x_t) sum_{t'>=t} gamma^t' w_{0:t'} (r_t' - b_t')``.
      For ``"per_decision_self_normalized"`` the K weights of each step t
      are normalised over the batch: ``w_{0:t}^k = K rho_{0:t}^k / sum_k rho_{0:t}^k``.
    - **Baseline** (``baseline=``, detached): ``"mean"`` the weighted batch
      mean, of the return ``b = sum w R / sum w`` (sequence) or of each
      step's reward ``b_t = sum_k w_{0:t}^k r_t^k / sum_k w_{0:t}^k``
      (per-decision); ``"value"`` the module's own V: ``b = V_i(x_0)``
      (sequence), or ``gamma^t w_{0:t} V_i(x_t)`` subtracted from the
      return of step t (per-decision); ``"none"``.
    - ``loss_value`` (Eq. 7): ``1/2 mean_{k,t} (V_i(x_t^k) - Y_t^k)^2``.
      Sequence weighting: ``Y_t = w(rho_{t:T-1}) G_t``,
      ``G_t = sum_{t'>=t} gamma^{t'-t} r_t'``. Per-decision:
      ``Y_t = sum_{t'>=t} gamma^{t'-t} w(rho_{t:t'}) r_t'`` (self-normalised
      over the batch for each pair ``(t, t')``).
    - ``value_loss="weighted"`` replaces Eq. 7's importance-weighted target
      by an importance-weighted regression on the plain return:
      ``loss_value = 1/2 mean_{k,t} c^k (V_i(x_t^k) - G_t^k)^2`` with
      ``c = min(1, rho(h))``, the ratio of the whole window truncated at 1:
      a regression under module i's own distribution of windows (whose
      minimiser is the weighted mean of the returns, whatever the weights'
      scale). A window another module generated weighs ~0 and leaves V_i
      where it is, where Eq. 7 pulls V_i towards 0 (target ~0) and a
      self-normalised target pulls it to that window's return. It suits
      the episodic mixture (Alg. 2), whose windows each come from one
      module (ratio exactly 1 for it).
    - ``value_loss="self_normalized"``: the same regression with the window
      weights normalised over the batch, ``c^k = K rho(h_k) / sum_j rho(h_j)``
      (a softmax of ``log rho(h)``, mean 1, finite with no clamp). It suits
      the per-step mixture (Alg. 1), where ``rho(h)`` of a 300-step window is
      ``e^-1000`` or less and ``min(1, rho(h))`` is exactly 0 for every
      window, so ``"weighted"`` leaves V_i where it is: here the windows
      most likely under pi_i carry the fit, on their plain returns. (Eq. 7
      with self-normalised per-decision weights counts a distant reward K
      times in the window that carries the weight and ~0 times in the others.)
    - **Bootstrap** (``bootstrap=``): the Monte Carlo target stops at the end
      of the window, so ``Y_t`` covers T - t steps only. With ``bootstrap``
      the tail is added: ``gamma^{T-t} w(rho_{t:T-1}) V_i(x_T)``, with
      ``x_T`` the last step's ``("next", "observation")`` and ``V_i``
      detached, so V_i estimates the same infinite-horizon value as SAC's V
      and DPG's Q (the mixing weights of Eq. 2 compare them). A sequence
      that ends inside the window is bootstrapped at its last step if it was
      truncated, not if it terminated (``("next", "terminated")``; without
      that key every done counts as terminated).
    - ``loss_bc``: ``bc_coef * KL(pi_bar || pi_i)`` at the sequences' states
      (Eq. 5); ``loss_actor + loss_bc`` is minus Eq. 6.

    A sequence that ends (``("next", "done")``) before step T is masked
    after its end. With ``bc_coef=0`` this is REINFORCE with importance
    sampling (Eq. 6 with eta = 0). The per-decision terms cost O(K T^2)
    memory and time (the ratios of every pair ``(t, t')``).

    Diagnostics: ``log_rho_mean``, ``log_rho_max`` (of ``log rho(h)``),
    ``rho_ess`` (effective sample size ``(sum w)^2 / sum w^2`` of the
    sequence weights ``w(rho(h))``, divided by K: 1 when all sequences count
    equally, 1/K when one sequence carries all the weight, 0 when every
    weight underflowed), ``rho_ess_per_decision`` (the same ESS / K of the
    prefix weights ``w(rho_{0:t})`` at each step t, averaged over the
    steps), ``rho_zero_frac`` (fraction of the weights of the policy term
    that are exactly 0 in float32: per sequence, or per step for
    per-decision weightings), ``return_mean``, ``baseline`` (the baseline of
    the return from step 0).

    Args:
        actor_network: a stochastic actor with ``dist_params`` or ``get_dist``.
        value_network: the state-value network V_i.

    Keyword Args:
        gamma (float): discount. Defaults to 0.99.
        weighting (str): one of ``WEIGHTINGS``: ``"multiple"``,
            ``"truncated"``, ``"self_normalized"`` (the paper's sequence
            weights, Eq. 3) or ``"per_decision_multiple"``,
            ``"per_decision_truncated"``, ``"per_decision_self_normalized"``.
            Defaults to ``"per_decision_self_normalized"``, the one whose
            policy gradient does not underflow over T = 300 steps.
        truncation (float): C for the truncated weightings. Defaults to 10.
        max_log_ratio (float): clamp of the log-ratios of the ``"multiple"``
            weightings. Defaults to 30. The self-normalised weightings need
            no clamp.
        baseline (str): ``"mean"``, ``"value"`` or ``"none"``. Defaults to ``"mean"``.
        value_loss (str): ``"target"`` (Eq. 7: regress V_i on the weighted
            target ``Y_t``), ``"weighted"`` (regress V_i on the return,
            each window weighted by ``min(1, rho(h))``) or ``"self_normalized"``
            (the same, each window weighted by ``K rho(h) / sum rho(h)``).
            Defaults to ``"target"``.
        bootstrap (bool, optional): add ``gamma^{T-t} w V_i(x_T)`` to the V
            targets. Defaults to ``None``: on for the per-decision
            weightings, off for the sequence weightings (Eq. 7 as printed).
        bc_coef (float): eta >= 0. Defaults to 0.
            A registered buffer, schedulable in torchrl's way (``_schedulable_buffers``):
            ``loss.bc_coef = 0.05`` writes it in place, and ``state_dict`` saves it.
        The BC targets are read from the batch (``tensor_keys.bc_action``; ``add_bc_targets``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> from crail_torchrl.modules import make_actor, make_critic
        >>> from crail_torchrl.objectives import ISReinforceLoss
        >>> spec = Bounded(-1.0, 1.0, (2,))
        >>> loss = ISReinforceLoss(make_actor("BASE", "stochastic", 3, spec), make_critic("BASE", "V", 3))
        >>> K, T = 4, 5
        >>> data = TensorDict({
        ...     "observation": torch.randn(K, T, 3), "action": spec.rand((K, T)),
        ...     "action_log_prob": torch.randn(K, T) + 60.0,  # pi_bar >> pi_i: rho(h) ~ e^-300
        ...     ("next", "observation"): torch.randn(K, T, 3),
        ...     ("next", "reward"): torch.randn(K, T, 1),
        ...     ("next", "done"): torch.zeros(K, T, 1, dtype=torch.bool)}, [K, T])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_bc', 'loss_value']
        >>> bool(out["loss_actor"].isfinite()), out["rho_zero_frac"].item()
        (True, 0.0)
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
            terminated (NestedKey): read under ``"next"`` when bootstrapping.
                Defaults to ``"terminated"``.
            bc_action (NestedKey): precomputed BC targets. Defaults to ``"bc_action"``.
            bc_log_prob (NestedKey): their log-probs. Defaults to ``"bc_action_log_prob"``.
            bc_mask (NestedKey): which states carry BC targets (optional). Defaults to ``"bc_mask"``.
        """

        action: NestedKey = "action"
        behaviour_log_prob: NestedKey = "action_log_prob"
        value: NestedKey = "state_value"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        bc_action: NestedKey = "bc_action"
        bc_log_prob: NestedKey = "bc_action_log_prob"
        bc_mask: NestedKey = "bc_mask"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    online_networks = ("actor_network", "value_network")
    out_keys = [
        "loss_actor", "loss_value", "loss_bc", "bc_kl", "bc_cross_entropy",
        "log_rho_mean", "log_rho_max", "rho_ess", "rho_ess_per_decision", "rho_zero_frac",
        "return_mean", "baseline",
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
        weighting: str = "per_decision_self_normalized",
        truncation: float = 10.0,
        max_log_ratio: float = 30.0,
        baseline: str = "mean",
        value_loss: str = "target",
        bootstrap: bool | None = None,
        bc_coef: float = 0.0,
    ) -> None:
        super().__init__()
        if weighting not in WEIGHTINGS:
            raise ValueError(f"Unknown weighting {weighting!r}; valid weightings: {list(WEIGHTINGS)}.")
        if baseline not in BASELINES:
            raise ValueError(f"Unknown baseline {baseline!r}; valid baselines: {list(BASELINES)}.")
        if value_loss not in VALUE_LOSSES:
            raise ValueError(f"Unknown value_loss {value_loss!r}; valid value losses: {list(VALUE_LOSSES)}.")
        if bootstrap not in (None, True, False):
            raise ValueError(f"Unknown bootstrap {bootstrap!r}; valid values: [None, True, False].")
        if not 0 <= gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}.")
        if not truncation > 0:
            raise ValueError(f"truncation (C) must be > 0, got {truncation!r}.")
        self.convert_to_functional(actor_network, "actor_network")
        self.convert_to_functional(value_network, "value_network")
        self.gamma = float(gamma)
        self.weighting = weighting
        self.per_decision = weighting in PER_DECISION_WEIGHTINGS
        self.base_weighting = weighting.removeprefix("per_decision_")
        self.bootstrap = self.per_decision if bootstrap is None else bool(bootstrap)
        self.log_truncation = math.log(truncation)
        self.max_log_ratio = check_coef("max_log_ratio", max_log_ratio)
        self.baseline = baseline
        self.value_loss = value_loss
        self._init_bc(bc_coef)

    # the returns of Eq. 3-4 are Monte Carlo (TD(1)) returns, importance-weighted, computed by the loss itself
    default_value_estimator = ValueEstimators.TD1

    def _forward_value_estimator_keys(self, **kwargs: Any) -> None:
        pass

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams: Any) -> Self:
        """Sets the discount; the estimator itself is the loss's own (``ValueEstimators.TD1`` only).

        The loss computes importance-weighted Monte Carlo returns over each
        sequence (Eq. 3-4; bootstrapped with V_i after the last step when
        ``bootstrap=True``), which is TD(1) with the ratios pi_i / pi_bar. A
        torchrl estimator (TD(0), TD(lambda), GAE, V-trace) would compute
        returns without these ratios, so it does not apply; ``weighting=``
        chooses how the ratios weight the returns instead.

        Raises:
            NotImplementedError: for any other ``value_type``, saying why.
            TypeError: for a keyword other than ``gamma``.
            ValueError: for a ``gamma`` outside [0, 1].
        """
        value_type = value_type or self.default_value_estimator
        if value_type != ValueEstimators.TD1:
            raise NotImplementedError(
                f"ISReinforceLoss computes its own importance-weighted Monte Carlo returns (Eq. 3-4, TD(1) with the "
                f"ratios pi_i / pi_bar); value_type={value_type} would ignore those ratios and is not supported "
                f"(valid: [ValueEstimators.TD1]). Choose the weighting with weighting= (valid: {list(WEIGHTINGS)})."
            )
        set_gamma(self, hyperparams)
        return self

    # ------------------------------------------------------------------ weights
    def _weights(self, log_rho: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Weights ``w(rho)`` of log-ratios (the base weighting), normalised over dim 0
        (the K sequences) for ``"self_normalized"``; entries outside ``mask`` get 0."""
        if self.base_weighting == "multiple":
            return log_rho.clamp(max=self.max_log_ratio).exp()
        if self.base_weighting == "truncated":
            return log_rho.clamp(max=self.log_truncation).exp()
        if mask is None:
            return self_normalized_weights(log_rho)
        w = torch.softmax(log_rho.masked_fill(~mask, -math.inf), dim=0) * mask.sum(0)
        return torch.where(mask, w, torch.zeros_like(w))  # all-masked columns: 0, not nan

    def importance_weights(self, log_ratio: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """The detached weights of the policy term, from per-step log-ratios ``log rho_t``.

        Args:
            log_ratio (Tensor): ``[K, T]``, ``log pi_i(u_t|x_t) - log pi_bar(u_t|x_t)``.
            valid (Tensor, optional): ``[K, T]`` bool, the steps that belong to
                the sequence's episode (a prefix of each row). Defaults to all.

        Returns:
            ``[K, T]`` prefix weights ``w(rho_{0:t})`` for per-decision weightings
            (0 after a sequence's end), ``[K]`` sequence weights ``w(rho(h))`` otherwise.
        """
        if valid is None:
            valid = torch.ones_like(log_ratio, dtype=torch.bool)
        log_ratio = torch.where(valid, log_ratio, torch.zeros_like(log_ratio)).detach()
        if not self.per_decision:
            return self._weights(log_ratio.sum(-1))
        w = self._weights(log_ratio.cumsum(-1), valid)
        return torch.where(valid, w, torch.zeros_like(w))

    def _discount_matrix(self, T: int, like: torch.Tensor) -> torch.Tensor:
        """``M[t, t'] = gamma^(t' - t)`` for ``t' >= t``, else 0: ``G = r @ M.T``."""
        idx = torch.arange(T, device=like.device)
        lag = idx[None, :] - idx[:, None]
        powers = torch.tensor(self.gamma, dtype=like.dtype, device=like.device) ** lag.clamp_min(0)
        return torch.where(lag >= 0, powers, torch.zeros_like(powers))

    @staticmethod
    def _ess(w: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``(sum w)^2 / sum w^2 / n`` over dim 0 (the valid entries), 0 where every weight is 0."""
        w = torch.where(mask, w, torch.zeros_like(w))
        w = w / w.amax(0).clamp_min(torch.finfo(w.dtype).tiny)  # ESS is scale-free: no underflow in w^2
        n = mask.sum(0).clamp_min(1)
        return w.sum(0).pow(2) / w.pow(2).sum(0).clamp_min(torch.finfo(w.dtype).tiny) / n

    # ------------------------------------------------------------------ loss
    def required_keys(self) -> list:
        keys, value_in = self.tensor_keys, list(self.value_network.in_keys)
        state = list(dict.fromkeys([*self.actor_network.in_keys, *value_in]))
        following = [("next", k) for k in value_in] if self.bootstrap else []
        return [*state, keys.action, keys.behaviour_log_prob, ("next", keys.reward), ("next", keys.done), *following]

    def missing_key_hint(self, key: NestedKey) -> str | None:
        if self.bootstrap and isinstance(key, tuple) and key[0] == "next" and key[1:] != (self.tensor_keys.reward,) \
                and key[1:] != (self.tensor_keys.done,):
            return ("bootstrap=True reads V_i at the last next state; pass bootstrap=False to fit V to the "
                    "Monte Carlo return alone.")
        return None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.ndim != 2:
            raise ValueError(
                f"ISReinforceLoss takes batches of sequences [B, T], got batch_size={tuple(tensordict.batch_size)}."
            )
        self.check_batch(tensordict)  # every key present (named if not), every value finite
        keys = self.tensor_keys
        B, T = tensordict.shape
        owner = type(self).__name__
        reward = read(tensordict, ("next", keys.reward), owner).reshape(B, T)
        done = read(tensordict, ("next", keys.done), owner).reshape(B, T)
        valid = first_episode_steps(done)
        maskf = valid.to(reward.dtype)
        discount = self.gamma ** torch.arange(T, dtype=reward.dtype, device=reward.device)

        # (loc, scale) are shared with the BC term: one policy forward and backward, not two
        log_pi, dist_params = actor_log_density_and_params(
            self.bound("actor_network"), tensordict, read(tensordict, keys.action, owner)
        )
        log_pi = log_pi.reshape(B, T)
        # Eq. 4: log rho_t, 0 after the sequence's end
        log_step_ratio = (log_pi.detach() - read(tensordict, keys.behaviour_log_prob, owner).reshape(B, T)) * maskf
        log_rho = log_step_ratio.sum(-1)
        returns = (discount * reward * maskf).sum(-1)

        value_in = {k: read(tensordict, k, owner) for k in self.value_network.in_keys}
        pred = call(self.bound("value_network"), None, value_in).reshape(B, T)
        tail = self._tail_value(tensordict, valid) if self.bootstrap else None

        if self.per_decision:
            loss_actor, b, w, target = self._per_decision_terms(log_pi, log_step_ratio, reward, valid, pred, tail)
            zero_frac = ((w == 0) & valid).sum() / valid.sum()
        else:
            loss_actor, b, w, target = self._sequence_terms(log_pi, log_step_ratio, reward, valid, pred, tail, returns)
            zero_frac = (w == 0).to(reward.dtype).mean()
        value_weight = maskf
        if self.value_loss != "target":
            weight, target = self._weighted_value_terms(log_step_ratio, reward, valid, tail)
            value_weight = maskf * weight
        loss_value = 0.5 * ((pred - target).pow(2) * value_weight).sum() / maskf.sum()

        with torch.no_grad():
            all_valid = torch.ones_like(log_rho, dtype=torch.bool)
            ess = self._ess(self._weights(log_rho), all_valid)
            prefix = self._weights(log_step_ratio.cumsum(-1), valid)
            ess_steps = self._ess(prefix, valid)
            ess_per_decision = ess_steps.sum() / valid.any(0).sum()
        out = {
            "loss_actor": loss_actor,
            "loss_value": loss_value,
            "log_rho_mean": log_rho.mean(),
            "log_rho_max": log_rho.max(),
            "rho_ess": ess,
            "rho_ess_per_decision": ess_per_decision,
            "rho_zero_frac": zero_frac.to(reward.dtype),
            "return_mean": returns.mean(),
            "baseline": b,
        }
        return self.add_bc_term(TensorDict(out, batch_size=[]), tensordict.reshape(-1), dist_params)

    @torch.no_grad()
    def _tail_value(self, tensordict: TensorDictBase, valid: torch.Tensor) -> torch.Tensor:
        """``[B]``: V_i at the next state of each sequence's last valid step, 0 where it terminated."""
        keys = self.tensor_keys
        B = valid.shape[0]
        last = valid.sum(-1) - 1
        rows = torch.arange(B, device=last.device)
        next_td = tensordict.get("next")
        missing = [k for k in self.value_network.in_keys if k not in next_td.keys(True)]
        if missing:
            raise KeyError(
                f"bootstrap=True reads V_i at the last next state, but the batch has no {[('next', k) for k in missing]}; "
                "pass bootstrap=False to fit V to the Monte Carlo return alone."
            )
        ended = next_td.get(keys.done).reshape(valid.shape)
        terminated = next_td.get(keys.terminated, None)
        terminated = ended if terminated is None else terminated.reshape(valid.shape)
        value = self.state_value(next_td[rows, last]).reshape(B)
        return torch.where(terminated[rows, last], torch.zeros_like(value), value)

    def _sequence_terms(
        self,
        log_pi: torch.Tensor,
        log_step_ratio: torch.Tensor,
        reward: torch.Tensor,
        valid: torch.Tensor,
        pred: torch.Tensor,
        tail: torch.Tensor | None,
        returns: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Paper Eq. 3 and Eq. 7 with one weight per sequence."""
        maskf = valid.to(reward.dtype)
        w = self._weights(log_step_ratio.sum(-1))
        with torch.no_grad():
            if self.baseline == "mean":
                b = (w * returns).sum() / w.sum().clamp_min(1e-12)
            elif self.baseline == "value":
                b = pred[:, 0].detach()
            else:
                b = torch.zeros((), dtype=reward.dtype, device=reward.device)
        # Eq. 3
        loss_actor = -(w * (returns - b) * (log_pi * maskf).sum(-1)).mean()

        # Eq. 7: Y_t = w(rho_{t:T-1}) G_t (+ gamma^{T-t} V(x_T))
        log_rho_to_go = log_step_ratio.flip(-1).cumsum(-1).flip(-1)
        reward_to_go = self._returns_to_go(reward, valid, tail)
        w_t = self._weights(log_rho_to_go, valid)
        target = (w_t * reward_to_go).detach()
        return loss_actor, b.mean(), w, target

    @torch.no_grad()
    def _weighted_value_terms(
        self, log_step_ratio: torch.Tensor, reward: torch.Tensor, valid: torch.Tensor, tail: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``value_loss="weighted"`` or ``"self_normalized"``: the window weights ``min(1, rho(h))`` or
        ``K rho(h) / sum rho(h)``, and the returns ``G_t`` (+ tail)."""
        log_rho = log_step_ratio.sum(-1, keepdim=True)
        if self.value_loss == "self_normalized":
            weight = self_normalized_weights(log_rho).expand_as(reward)
        else:
            weight = log_rho.clamp(max=0.0).exp().expand_as(reward)
        return weight, self._returns_to_go(reward, valid, tail)

    def _discounted_tail(self, valid: torch.Tensor, tail: torch.Tensor) -> torch.Tensor:
        """``gamma^{T_h - t} V(x_{T_h})`` at every valid step ``t`` of a window ending at ``T_h``, ``[B, T]``."""
        steps_left = valid.sum(-1, keepdim=True) - torch.arange(valid.shape[-1], device=valid.device)
        return self.gamma ** steps_left.clamp_min(0) * tail[:, None] * valid.to(tail.dtype)

    def _returns_to_go(self, reward: torch.Tensor, valid: torch.Tensor, tail: torch.Tensor | None) -> torch.Tensor:
        """``G_t = sum_{t'>=t} gamma^{t'-t} r_t'`` over the valid steps, plus the discounted tail value."""
        returns = (reward * valid.to(reward.dtype)) @ self._discount_matrix(reward.shape[-1], reward).T
        return returns if tail is None else returns + self._discounted_tail(valid, tail)

    def _per_decision_terms(
        self,
        log_pi: torch.Tensor,
        log_step_ratio: torch.Tensor,
        reward: torch.Tensor,
        valid: torch.Tensor,
        pred: torch.Tensor,
        tail: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-decision importance sampling (Precup et al. 2000) of Eq. 3 and Eq. 7."""
        B, T = reward.shape
        maskf = valid.to(reward.dtype)
        idx = torch.arange(T, device=reward.device)
        discount = self.gamma ** idx.to(reward.dtype)
        # log rho_{t:t'} = L_{t'} - L_{t-1}, L the running sum of log rho_t, for t' >= t
        cum = log_step_ratio.cumsum(-1)
        before = torch.cat([torch.zeros_like(cum[:, :1]), cum[:, :-1]], -1)
        log_rho_span = cum[:, None, :] - before[:, :, None]  # [B, t, t']
        span_mask = (idx[None, :] >= idx[:, None]) & valid[:, None, :]
        w_span = self._weights(log_rho_span, span_mask)
        w_span = torch.where(span_mask, w_span, torch.zeros_like(w_span))
        w = self.importance_weights(log_step_ratio, valid)  # w_{0:t'}, the policy's weights

        # Eq. 3, per decision: sum_t log pi_t sum_{t'>=t} gamma^t' w_{0:t'} (r_t' - b_t')
        with torch.no_grad():
            weighted = w * reward * maskf
            if self.baseline == "mean":
                b_step = weighted.sum(0) / (w * maskf).sum(0).clamp_min(1e-12)
                weighted = w * (reward - b_step) * maskf
                b = (discount * b_step).sum()
            reward_to_go = (discount * weighted).flip(-1).cumsum(-1).flip(-1)
            if self.baseline == "value":
                reward_to_go = reward_to_go - discount * w * pred.detach() * maskf
                b = pred[:, 0].detach().mean()
            elif self.baseline == "none":
                b = torch.zeros((), dtype=reward.dtype, device=reward.device)
        loss_actor = -(log_pi * maskf * reward_to_go).sum(-1).mean()

        # Eq. 7, per decision: Y_t = sum_{t'>=t} gamma^{t'-t} w(rho_{t:t'}) r_t' (+ tail)
        lagged = self._discount_matrix(T, reward)  # gamma^{t'-t}
        target = torch.einsum("btu,tu,bu->bt", w_span, lagged, reward * maskf)
        if tail is not None:
            last = (valid.sum(-1) - 1)[:, None, None].expand(B, T, 1)
            w_last = w_span.gather(-1, last).squeeze(-1)  # w(rho_{t:T-1}), the weight of the last reward
            target = target + w_last * self._discounted_tail(valid, tail)
        return loss_actor, b, w, target.detach()

    # ------------------------------------------------------------------ V for the mixture
    @torch.no_grad()
    def state_value(self, tensordict: TensorDictBase) -> torch.Tensor:
        """V_i(x) with the parameters being trained, shape ``[*batch, 1]``."""
        return call(self.bound("value_network"), None, {k: tensordict.get(k) for k in self.value_network.in_keys})

    def state_value_network(self) -> LossStateValue:
        """A TensorDict module writing ``"state_value"`` = :meth:`state_value`, for the mixture."""
        return LossStateValue(self, self.value_network.in_keys, self.tensor_keys.value)
