"""RBF approximators on HalfCheetah-v5: input standardisation and Adam step sizes.

Two measurements, one process and one thread each (15 s to 5 minutes):

    python bench/rbf_sweep.py bases                      # active bases per state, Q's response to u
    python bench/rbf_sweep.py sweep --algo sac --lrs 3e-4 3e-3 1e-2 3e-2 --seeds 0
    python bench/rbf_sweep.py sweep --algo dpg --lrs 1e-3 3e-3 1e-2 3e-2 --seeds 0
    python bench/rbf_sweep.py sweep --algo reinforce --lrs 1e-4 1e-3 3e-3 1e-2 --seeds 0
    python bench/rbf_sweep.py sweep --algo sac --lrs 1e-2 --frames 20000 --frames-per-batch 1000 --eval-episodes 3
    python bench/rbf_sweep.py sweep --algo sac --lrs 1e-2 --actor-lr 1e-3 --frames 20000 --frames-per-batch 1000 --eval-episodes 3

``bases`` collects warm-up frames with a fresh RBF x SAC module (its initial
policy, as a training run does), fits the input standardisation on them and
measures, on held-out frames of the same policy and of the shipped CPG gait
(a running cheetah), how many of the 64 bases a state uses:
``exp(entropy(b(x)))`` and the count of bases with ``b_j(x) > 0.01``. For Q
networks it also prints the mean norm of ``d b(x, u) / d u``, which scales
the Q's response to the action for any readout.

``sweep`` trains one RBF module alone (``sac-rbf`` or ``dpg-rbf``, no BC
term) for each step size: ``--warmup`` frames collected by the module
itself, then the inputs are fitted (``fit_rbf_inputs`` on the loss) and one
update is made per env step (``--no-fit`` keeps raw inputs). It prints the
mean ``|tanh(loc)|`` of the greedy action on stored states at the middle and
the end, the mean return of ``--eval-episodes`` deterministic 1000-step
episodes (eval env seed ``seed + 1000``) at the end next to the zero-action
return of the same episodes, and the mean return of the last 3 training
episodes, and, at the end, how the greedy action varies across stored states
(its spread, the mean pre-tanh ``|loc|`` and the fraction saturated).
``--actor-lr`` gives the actor its own step size, ``--num-bases`` sets the
bases of every RBF network (``--algo sac2``: the modern SAC on RBF
networks). Results: docs/approximators.md.
"""
from __future__ import annotations

import argparse
import logging
import time
import warnings

import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type

from crail_torchrl.envs import make_env
from crail_torchrl.learner import CRAIL, make_replay_buffers, sample_sequences
from crail_torchrl.networks import DEFAULT_INPUT_QUANTILE, NormalizedRBF, fit_rbf_inputs
from crail_torchrl.networks.presets import PRESETS, ROLES, ApproximatorSpec

warnings.filterwarnings("ignore", category=DeprecationWarning)
warnings.filterwarnings("ignore", message=".*TensorDict.from_any.*")
warnings.filterwarnings("ignore", message="The name target_actor_network_params")  # torchrl's, at SACLoss init
warnings.filterwarnings("ignore", message="every module of this mixture is deterministic")  # dpg-rbf alone: meant

TASK = "halfcheetah"
logging.getLogger("torchrl").setLevel(logging.WARNING)


# ----------------------------------------------------------------------------- data
def collect(policy, seed: int, frames: int, primer=None) -> TensorDict:
    """``frames`` steps of ``policy`` (exploring) on HalfCheetah-v5, flat."""
    env = make_env(TASK, "gymnasium", seed=seed)
    if primer is not None:
        env.append_transform(primer)
    collector = Collector(env, policy, frames_per_batch=frames, total_frames=frames,
                          exploration_type=ExplorationType.RANDOM)
    data = next(iter(collector)).reshape(-1)
    collector.shutdown()
    return data


def episode_return(policy, seed: int, steps: int = 1000, episodes: int = 1) -> float:
    """Mean return of ``episodes`` deterministic episodes of one env seeded ``seed``."""
    env = make_env(TASK, "gymnasium", seed=seed)
    returns = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            returns.append(env.rollout(steps, policy, break_when_any_done=True)["next", "reward"].sum().item())
    return sum(returns) / len(returns)


def zero_action(td: TensorDict) -> TensorDict:
    return td.set("action", torch.zeros(*td.batch_size, 6))


# ----------------------------------------------------------------------------- bases
OPTIONS = {  # name -> fit_inputs kwargs (None: raw inputs)
    "raw": None,
    "std": {"method": "std"},
    "quantile 10-90%": {"method": "quantile", "quantile": 0.10},
    "quantile 5-95%": {"method": "quantile", "quantile": 0.05},
    "quantile 1-99%": {"method": "quantile", "quantile": 0.01},
    "min-max": {"method": "quantile", "quantile": 0.0},
}


RIDGES = (1e-4, 1e-3, 1e-2, 1e-1, 1.0)


def readout(net: NormalizedRBF, x, y, ridge: float) -> torch.Tensor:
    """The least-squares readout ``W`` (ridge ``ridge``) of ``y`` on the bases of ``net``."""
    with torch.no_grad():
        b = net.bases(x).double()
        return torch.linalg.solve(b.T @ b + ridge * torch.eye(b.shape[-1], dtype=b.dtype), b.T @ y.double()).float()


def ridge_r2(net: NormalizedRBF, x_fit, y_fit, x_test, y_test) -> float:
    """Held-out R^2 of the least-squares readout on the bases of ``net`` (best ridge of ``RIDGES``)."""
    best = -float("inf")
    for ridge in RIDGES:
        with torch.no_grad():
            pred = net.bases(x_test) @ readout(net, x_fit, y_fit, ridge)
        best = max(best, (1 - (pred - y_test).square().sum() / (y_test - y_test.mean()).square().sum()).item())
    return best


def action_target(u: torch.Tensor) -> torch.Tensor:
    """A Q that only the action moves: -||u - 0.5||^2, its gradient -2 (u - 0.5)."""
    return -(u - 0.5).square().sum(-1, keepdim=True)


def action_gradient_cosine(net: NormalizedRBF, x_fit, y_fit, obs, act, ridge: float = 1e-2) -> float:
    """Mean cosine between d Q / d u of the fitted readout and the true gradient of ``action_target``."""
    w = readout(net, x_fit, y_fit, ridge)
    u = act.clone().requires_grad_(True)
    (g,) = torch.autograd.grad((net.bases(obs, u) @ w).sum(), u)
    return torch.nn.functional.cosine_similarity(g, -2 * (act - 0.5), dim=-1).mean().item()


def run_bases(args) -> None:
    torch.manual_seed(args.seed)
    env = make_env(TASK, "gymnasium", seed=args.seed)
    obs_dim, spec = env.observation_spec["observation"].shape[-1], env.full_action_spec["action"]
    act_dim = spec.shape[-1]
    crail = CRAIL.build(["sac-rbf"], obs_dim, spec, bc_coef=0.0)
    t0 = time.perf_counter()
    warm = collect(crail.mixture, args.seed, args.warmup)
    test = collect(crail.mixture, args.seed + 1, args.frames)
    from crail_torchrl.modules.cpg_params import halfcheetah_cpg

    cpg_policy = halfcheetah_cpg("gymnasium")
    cpg = collect(cpg_policy, args.seed + 2, args.frames, primer=cpg_policy.controller.make_tensordict_primer())
    print(f"collected in {time.perf_counter() - t0:.0f} s; warm-up obs std per dim: "
          f"{[round(v, 1) for v in warm['observation'].std(0).tolist()]}")
    print(f"|obs| max: warm-up {warm['observation'].abs().max():.1f}, CPG gait {cpg['observation'].abs().max():.1f}")

    def mean(v):
        return sum(v) / len(v)

    def nets(in_features, fit_kwargs, fit_x, dims=None):
        for draw in range(args.draws):
            net = NormalizedRBF(in_features, 1, 64, generator=torch.Generator().manual_seed(draw))
            if fit_kwargs is not None:
                net.fit_inputs(fit_x, dims=dims, **fit_kwargs)
            yield net

    def spread(net, x):
        with torch.no_grad():
            return net.active_bases(x).mean().item(), (net.bases(x) > 0.01).sum(-1).float().mean().item()

    r = lambda td: td["next", "reward"]  # noqa: E731

    def split(td):  # a random half to fit readouts on, the other half to measure on
        perm = torch.randperm(len(td), generator=torch.Generator().manual_seed(0))
        return td[perm[: len(td) // 2]], td[perm[len(td) // 2:]]
    print(f"\nV / pi networks ({obs_dim} inputs, 64 bases, mean of {args.draws} centre draws), fitted on "
          f"{args.warmup} warm-up frames of the initial policy; measured on {args.frames} held-out frames of "
          f"the initial policy and of the CPG gait. R2: R^2 of the least-squares readout for the reward, "
          f"fitted on a random half of the frames, measured on the other half (best ridge of {RIDGES})")
    print(f"{'inputs':<18}{'exp(H)':>8}{'b>0.01':>8}{'R2':>7}{'CPG: exp(H)':>13}{'b>0.01':>8}{'R2':>7}")
    for name, kw in OPTIONS.items():
        rows = []
        for net in nets(obs_dim, kw, warm["observation"]):
            row = []
            for td in (test, cpg):
                a, b = split(td)
                row += [*spread(net, td["observation"]),
                        ridge_r2(net, a["observation"], r(a), b["observation"], r(b))]
            rows.append(row)
        m = [mean(c) for c in zip(*rows)]
        print(f"{name:<18}{m[0]:>8.1f}{m[1]:>8.1f}{m[2]:>7.2f}{m[3]:>13.1f}{m[4]:>8.1f}{m[5]:>7.2f}")

    q_opts = {"raw": (None, None)}
    for name, kw in OPTIONS.items():
        if kw is not None:
            q_opts[f"{name}, obs only"] = (kw, slice(0, obs_dim))
            q_opts[f"{name}, obs+action"] = (kw, None)
    fit_half, test_half = split(test)
    xw = torch.cat([warm["observation"], warm["action"]], -1)
    xa = torch.cat([fit_half["observation"], fit_half["action"]], -1)
    xt = torch.cat([test_half["observation"], test_half["action"]], -1)
    print(f"\nQ networks ({obs_dim}+{act_dim} inputs); readouts fitted on a random half of the held-out "
          f"initial-policy frames, measured on the other half. R2 r: reward r(x, u); "
          f"R2 u: the action-only target -||u - 0.5||^2; cos: mean "
          f"cosine of that readout's d Q / d u (ridge 1e-2) with the true gradient -2 (u - 0.5)")
    print(f"{'inputs':<30}{'exp(H)':>8}{'b>0.01':>8}{'R2 r':>7}{'R2 u':>7}{'cos':>7}")
    for name, (kw, dims) in q_opts.items():
        rows = []
        for net in nets(obs_dim + act_dim, kw, xw, dims):
            rows.append((*spread(net, xt), ridge_r2(net, xa, r(fit_half), xt, r(test_half)),
                         ridge_r2(net, xa, action_target(fit_half["action"]), xt, action_target(test_half["action"])),
                         action_gradient_cosine(net, xa, action_target(fit_half["action"]), test_half["observation"],
                                                test_half["action"])))
        m = [mean(c) for c in zip(*rows)]
        print(f"{name:<30}{m[0]:>8.1f}{m[1]:>8.1f}{m[2]:>7.2f}{m[3]:>7.2f}{m[4]:>7.2f}")


# ----------------------------------------------------------------------------- sweep
def greedy_abs_action(actor, states: TensorDict) -> float:
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return actor(states.select("observation").clone())["action"].abs().mean().item()


def greedy_statistics(actor, states: TensorDict) -> dict:
    """The greedy action tanh(loc) at ``states``: mean |tanh(loc)|, its std across states (a state-blind policy
    has 0), mean |loc| and the fraction of saturated pre-tanh means (|loc| > 2, where tanh' < 0.08)."""
    with torch.no_grad():
        loc, _ = actor.dist_params(states.select("observation").clone())
    u = loc.tanh()
    return {"abs": u.abs().mean().item(), "spread": u.std(0).mean().item(), "loc": loc.abs().mean().item(),
            "saturated": (loc.abs() > 2).float().mean().item()}


def split_actor_step_size(module, actor_lr: float) -> None:
    """Gives the actor of ``module`` its own Adam step size; its critics keep theirs."""
    actor = {id(t) for t in module.loss.actor_network_params.values(True, True)}
    params = list(module.loss.parameters())
    critic_lr = module.optimizer.param_groups[0]["lr"]
    module.optimizer = torch.optim.Adam(
        [{"params": [q for q in params if id(q) in actor], "lr": actor_lr},
         {"params": [q for q in params if id(q) not in actor], "lr": critic_lr}], fused=True)


def train_one(args, lr: float, seed: int) -> dict:
    torch.manual_seed(seed)
    env = make_env(TASK, "gymnasium", seed=seed)
    obs_dim, spec = env.observation_spec["observation"].shape[-1], env.full_action_spec["action"]
    description = f"{args.algo}-rbf"
    alpha = {} if args.alpha is None else {"alpha_init": args.alpha, "fixed_alpha": True}
    crail = CRAIL.build([description], obs_dim, spec, lr={args.algo: lr}, bc_coef=0.0,
                        **({f"{args.algo}_kwargs": alpha} if alpha else {}))
    module = crail.modules[f"{args.algo}_rbf"]
    if args.actor_lr is not None:
        split_actor_step_size(module, args.actor_lr)
    transitions, sequences = make_replay_buffers(args.frames, args.batch_size, 4, 300)
    sequential = module.data == "sequences"  # REINFORCE: K = 4 sequences of T = 300 steps
    collector = Collector(env, crail.mixture, frames_per_batch=args.frames_per_batch, total_frames=args.frames,
                          exploration_type=ExplorationType.RANDOM)
    frames, checks, t0, t_update, train_returns = 0, {}, time.perf_counter(), 0.0, []
    check_at = sorted({args.frames // 2, args.frames})
    fitted = None
    for data in collector:
        transitions.extend(data.reshape(-1))
        done = data["next", "done"].reshape(-1)
        train_returns += data["next", "episode_reward"].reshape(-1)[done].tolist()
        frames += data.numel()
        if frames < args.warmup:
            continue
        if fitted is None:
            stored = transitions.storage[: len(transitions)]
            fitted = fit_rbf_inputs(module.loss, stored["observation"], stored["action"], method=args.method,
                                    quantile=args.quantile) \
                if args.fit else []
            new = frames - args.warmup  # updates for the frames past the warm-up
        else:
            new = data.numel()
        t = time.perf_counter()
        for _ in range(new):
            if sequential:
                crail.update(None, sample_sequences(sequences))
            else:
                crail.update(transitions.sample(), None)
        t_update += time.perf_counter() - t
        for at in check_at:
            if at not in checks and frames >= at:
                checks[at] = greedy_abs_action(module.actor, transitions.sample())
    final = greedy_statistics(module.actor, transitions.sample()) if hasattr(module.actor, "dist_params") else {}
    collector.shutdown()
    ret = episode_return(module.actor, seed + 1000, episodes=args.eval_episodes)
    last = train_returns[-3:]
    return {"checks": checks, "final": final, "return": ret, "train": sum(last) / len(last) if last else float("nan"),
            "updates": module.num_updates, "fitted": fitted,
            "ms_per_update": 1e3 * t_update / max(module.num_updates, 1), "seconds": time.perf_counter() - t0}


def run_sweep(args) -> None:
    zero = {s: episode_return(zero_action, s + 1000, episodes=args.eval_episodes) for s in args.seeds}
    print(f"{args.algo}-rbf alone on HalfCheetah-v5: {args.frames} frames, warm-up {args.warmup} "
          f"(inputs {f'fitted, {args.method} {args.quantile}' if args.fit else 'raw'}), 1 update per frame after it, "
          f"batch {args.batch_size}; greedy |tanh(loc)| on {args.batch_size} stored states; "
          f"mean return of {args.eval_episodes} deterministic episode(s) (eval seed = seed + 1000); train: "
          f"mean return of the last 3 training episodes (exploring)")
    print(f"{args.num_bases} bases per network; actor step size "
          f"{'as the critics' if args.actor_lr is None else args.actor_lr}; temperature "
          f"{'tuned from 1' if args.alpha is None else f'fixed at {args.alpha}'}; at the end, on {args.batch_size} stored "
          "states: spread = std of tanh(loc) across states, |loc| = mean pre-tanh |loc|, sat = fraction |loc| > 2")
    half = args.frames // 2
    print(f"{'lr':>8}{'seed':>6}{f'|a| @{half}':>12}{f'|a| @{args.frames}':>12}{'return':>10}{'zero-action':>13}"
          f"{'train (last 3)':>16}{'spread':>8}{'|loc|':>7}{'sat':>6}"
          f"{'updates':>9}{'ms/upd':>8}{'s':>6}")
    for seed in args.seeds:
        for lr in args.lrs:
            out = train_one(args, lr, seed)
            c, f, nan = out["checks"], out["final"], float("nan")
            print(f"{lr:>8.0e}{seed:>6}{c.get(half, float('nan')):>12.3f}{c.get(args.frames, float('nan')):>12.3f}"
                  f"{out['return']:>10.1f}{zero[seed]:>13.1f}{out['train']:>16.1f}"
                  f"{f.get('spread', nan):>8.2f}{f.get('loc', nan):>7.2f}{f.get('saturated', nan):>6.2f}"
                  f"{out['updates']:>9}{out['ms_per_update']:>8.1f}"
                  f"{out['seconds']:>6.0f}", flush=True)
    if args.fit:
        print(f"fitted: {out['fitted']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    b = sub.add_parser("bases", help="active bases per state: raw vs fitted inputs")
    b.add_argument("--warmup", type=int, default=1000, help="frames the statistics are fitted on")
    b.add_argument("--frames", type=int, default=1000, help="held-out frames per source")
    b.add_argument("--draws", type=int, default=3, help="random centre draws averaged")
    b.add_argument("--seed", type=int, default=0)
    s = sub.add_parser("sweep", help="Adam step sizes of one RBF module")
    s.add_argument("--algo", choices=["sac", "sac2", "dpg", "reinforce"], default="sac")
    s.add_argument("--lrs", type=float, nargs="+", default=[3e-4, 3e-3, 1e-2, 3e-2], help="Adam step sizes")
    s.add_argument("--seeds", type=int, nargs="+", default=[0])
    s.add_argument("--frames", type=int, default=5000, help="total env frames")
    s.add_argument("--warmup", type=int, default=1000, help="frames before the fit and the first update")
    s.add_argument("--frames-per-batch", type=int, default=250)
    s.add_argument("--batch-size", type=int, default=256)
    s.add_argument("--method", choices=["quantile", "std"], default="quantile", help="input standardisation")
    s.add_argument("--quantile", type=float, default=DEFAULT_INPUT_QUANTILE, help="lower quantile of --method quantile")
    s.add_argument("--no-fit", dest="fit", action="store_false", help="keep raw inputs")
    s.add_argument("--eval-episodes", type=int, default=1, help="deterministic episodes at the end")
    s.add_argument("--num-bases", type=int, default=64, help="bases of every RBF network (Table 2: 64)")
    s.add_argument("--actor-lr", type=float, default=None, help="the actor's own Adam step size (default: --lrs)")
    s.add_argument("--alpha", type=float, default=None,
                   help="keep SAC's temperature fixed at this value, as the paper does (default: tuned from 1)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if args.command == "sweep" and args.alpha is not None and (args.algo not in ("sac", "sac2") or not args.alpha > 0):
        parser.error(f"--alpha {args.alpha} needs --algo sac or sac2 (got {args.algo}) and a value > 0.")
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    if args.command == "sweep" and args.num_bases != 64:  # every RBF network of the modules built below
        PRESETS["RBF"] = {role: ApproximatorSpec("rbf", (args.num_bases,)) for role in ROLES}
    run_bases(args) if args.command == "bases" else run_sweep(args)


if __name__ == "__main__":
    main()
