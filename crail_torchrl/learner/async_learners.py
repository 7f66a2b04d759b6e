"""Asynchronous module learners: every group of modules trains on its own clock from the shared replay data.

The paper's section 5: "the modules with the RBF networks had to wait until the
modules with deep neural networks completed their computations". Here each group
of modules trains in a worker of its own (a process on this machine, or a Ray task
anywhere on a Ray cluster); the main process collects with the mixture of the
modules' latest published parameters and stores the data.

Data, parameters and versions flow like this:

- The main process stores every batch in the replay data that all learners
  sample (:mod:`~crail_torchrl.learner.async_transport`), and raises the update
  ceiling: each module may have made at most ``floor(allowance)`` updates,
  ``allowance`` = updates_per_frame x the frames collected since updates began,
  the number of updates the synchronous loop would have made.
- A learner updates each of its modules that is under the ceiling, one update per
  step (SAC and DPG on a batch of transitions, REINFORCE and the fixed controllers'
  V on a batch of sequences, with one BC sample of the mixture per batch, as
  :meth:`CRAIL.update`). After every ``sync_every`` updates of a module it
  publishes the module's loss state, whose version is the module's update count,
  and pulls the other modules' latest published states.
- Before every batch the main process pulls the latest published state of every
  module into its mixture; the versions that acted on a batch are stored with it
  (:data:`VERSION_KEY`, ``[*batch, M]``, ``-1`` for frames no module acted on).

On Ray, ``placement`` puts each group's learner on a node that holds a Ray
custom resource of the group's choice (:class:`PlacedRayTransport`); every
learner's ``("ready", worker, node)`` report names the node it runs on, and a
learner lost with its node is named with that node.
"""
from __future__ import annotations

import io
import math
import sys
import time
import traceback
import warnings
from typing import Any, Callable, Mapping, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import TensorDictReplayBuffer

from crail_torchrl.learner.async_transport import (Buffers, Control, LearnerEnd, RayTransport, Report, SharedMemoryTransport,
                                                   _cpu_state, _Hub, _RayEnd)
from crail_torchrl.learner.checkpoint import buffer_state
from crail_torchrl.learner.crail import CRAIL
from crail_torchrl.learner.module import LearningModule

__all__ = ["AsyncLearners", "BACKENDS", "GROUPINGS", "LearnerError", "PlacedRayTransport", "VERSION_KEY", "approximator",
           "check_placement", "resolve_groups"]

BACKENDS = ("processes", "ray")
# one worker per module | per approximator (the fixed controllers together) | one worker for all modules
GROUPINGS = ("module", "approximator", "all")
VERSION_KEY = "module_versions"
IDLE_SECONDS = 0.002  # a learner with nothing to update waits this long before it looks again
IDLE_PULL_SECONDS = 0.05  # and pulls the other modules' states at most this often meanwhile
PLACEMENT_AMOUNT = 0.001  # of its placement resource a learner asks for: a node's resource of 1 takes up to 1000 learners


class LearnerError(RuntimeError):
    """A learner worker failed; the message holds its modules and its traceback."""


def approximator(module: LearningModule) -> str:
    """The approximator of a module built by :meth:`CRAIL.build` (``"rbf"`` for ``sac_rbf``); ``"fixed"`` for
    the fixed controllers."""
    return "fixed" if module.algorithm == "fixed" else module.name.removeprefix(f"{module.algorithm}_")


def resolve_groups(approximators: Mapping[str, str], groups: str | Sequence[Sequence[str]], key: str = "groups") -> list[list[str]]:
    """Which modules share a worker.

    Args:
        approximators (mapping): module name -> its approximator (:func:`approximator`), in mixture order.
        groups: ``"module"`` (a worker each), ``"approximator"`` (a worker per approximator, the
            fixed controllers together), ``"all"`` (one worker), or a list of lists of module
            names that holds every module once.
        key (str): the name of ``groups`` in error messages.

    Examples:
        >>> resolve_groups({"sac_nn": "nn", "sac_rbf": "rbf", "dpg_nn": "nn"}, "approximator")
        [['sac_nn', 'dpg_nn'], ['sac_rbf']]
    """
    names = list(approximators)
    if isinstance(groups, str):
        if groups not in GROUPINGS:
            raise ValueError(f"Unknown {key} {groups!r}; valid: {list(GROUPINGS)} or a list of lists of module names {names}.")
        if groups == "module":
            return [[n] for n in names]
        if groups == "all":
            return [names]
        by: dict[str, list[str]] = {}
        for name in names:
            by.setdefault(approximators[name], []).append(name)
        return list(by.values())
    out = [list(g) for g in groups] if isinstance(groups, Sequence) and all(isinstance(g, Sequence) and not isinstance(g, str)
                                                                             for g in groups) else None
    listed = [n for g in out or [] for n in g]
    if out is None or any(not g for g in out) or sorted(listed) != sorted(names):
        raise ValueError(
            f"{key}={groups!r} must be one of {list(GROUPINGS)} or a list of non-empty lists that holds every module "
            f"once; the modules are {names}" + (f" (unknown: {sorted(set(listed) - set(names))})" if set(listed) - set(names) else "")
            + (f" (missing: {sorted(set(names) - set(listed))})" if out is not None and set(names) - set(listed) else "") + "."
        )
    return out


def check_placement(groups: Sequence[Sequence[str]], placement: Sequence[str | None] | None, key: str = "placement") -> None:
    """``placement``: ``None`` (every learner anywhere on the Ray cluster), or one entry per group of ``groups``,
    in their order: the name of a Ray custom resource (the group's learner runs on a node that holds it) or
    ``None`` (anywhere).

    Examples:
        >>> check_placement([["sac_nn", "dpg_nn"], ["sac_rbf"]], ["big", None])
    """
    if placement is None:
        return
    entries = list(placement) if isinstance(placement, Sequence) and not isinstance(placement, str) else None
    if entries is None or any(not (e is None or (isinstance(e, str) and e)) for e in entries):
        raise ValueError(f"{key} must be null (every learner anywhere) or a list of one Ray resource name (or null: "
                         f"anywhere) per group {[list(g) for g in groups]}, got {placement!r}.")
    if len(entries) != len(groups):
        raise ValueError(f"{key}={entries!r} has {len(entries)} entries for {len(groups)} groups {[list(g) for g in groups]}; "
                         "give one Ray resource name (or null: anywhere) per group, in that order.")


def _node_id() -> str | None:
    """The Ray node this process runs on, ``None`` outside Ray (a worker process: torchrl imports Ray there too)."""
    ray = sys.modules.get("ray")
    return ray.get_runtime_context().get_node_id() if ray is not None and ray.is_initialized() else None


# ----------------------------------------------------------------------------- a learner
def run_learner(index: int, blob: bytes, group: Sequence[str], end: LearnerEnd, sync_every: int, seed: int, threads: int) -> None:
    """One worker: trains the modules ``group`` of the learner saved in ``blob`` until told to stop.

    Runs in a worker process or a Ray task. An error is reported (``("error", index, traceback)``)
    before it is raised again.
    """
    try:
        _train(index, blob, group, end, sync_every, seed, threads)
    except BaseException:
        end.report(("error", index, traceback.format_exc()))
        raise


def _train(index: int, blob: bytes, group: Sequence[str], end: LearnerEnd, sync_every: int, seed: int, threads: int) -> None:
    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)  # as the training loop: tiny importance weights make denormal floats
    torch.manual_seed(seed)
    warnings.filterwarnings("ignore", category=DeprecationWarning, module="torchrl|tensordict")
    crail: CRAIL = torch.load(io.BytesIO(blob), weights_only=False)
    own = [crail.modules[n] for n in group]
    held = {n: m.num_updates for n, m in crail.modules.items() if n not in group}  # the other modules' versions here
    for module in own:
        end.publish(module)
    end.report(("ready", index, _node_id()))
    terms: dict[str, dict[str, list[float]]] = {m.name: {} for m in own}
    answered, pulled = 0, time.monotonic()
    while True:
        if not end.parent_alive():
            return  # no one to report to (a large report could block on a full pipe)
        control = end.control()
        if control.request > answered:  # a checkpoint: the live states of this worker's modules
            answered = control.request
            end.report(("state", index, answered, _states(own)))
        if control.stop:
            break
        ready = [] if control.paused else [m for m in own if m.num_updates < math.floor(control.allowance)]
        batches = {data: end.sample(data) for data in dict.fromkeys(m.data for m in ready)}
        ready = [m for m in ready if batches[m.data] is not None]
        if not ready:
            if time.monotonic() - pulled > IDLE_PULL_SECONDS:
                end.pull(crail, held)
                pulled = time.monotonic()
            time.sleep(IDLE_SECONDS)
            continue
        # one BC sample of the mixture (own modules live, the others as last pulled) per batch, Eq. 5 and 16
        transitions, sequences = crail.add_bc_targets(
            [batches.get("transitions"), batches.get("sequences")], ["transitions", "sequences"])
        published = False
        for module in ready:
            out = crail.update_module(module.name, transitions if module.data == "transitions" else sequences)
            for k, v in out.items():
                if v.numel() == 1:
                    terms[module.name].setdefault(k, []).append(v.item())
            if module.num_updates % sync_every == 0:
                end.publish(module)
                end.report(("logs", module.name, module.num_updates, {k: sum(v) / len(v) for k, v in terms[module.name].items()}))
                terms[module.name] = {}
                published = True
        if published:
            end.pull(crail, held)
            pulled = time.monotonic()
    for module in own:
        end.publish(module)
    end.report(("final", index, _states(own)))


def _states(modules: Sequence[LearningModule]) -> bytes:
    buf = io.BytesIO()
    torch.save({m.name: m.state_dict() for m in modules}, buf)
    return buf.getvalue()


def _unpack(blob: bytes) -> dict[str, dict]:
    return torch.load(io.BytesIO(blob), map_location="cpu", weights_only=False)


# ----------------------------------------------------------------------------- placement on a Ray cluster
STANDARD_RESOURCES = ("CPU", "GPU", "memory", "object_store_memory")  # every other one without ":" is a custom resource


class PlacedRayTransport(RayTransport):
    """:class:`RayTransport` with a node chosen for every learner: the learner of group ``i`` runs on a node
    that holds Ray custom resource ``placement[i]`` (``ray start --resources='{"<name>": 1}'``; ``None``:
    anywhere), and the hub runs on this process's node, so that the replay data and the published states
    outlive any other node.

    Args:
        crail, transitions, make_replay, num_cpus: as :class:`RayTransport`.
        placement (sequence): per learner, in the order they start, a Ray resource name or ``None``.
    """

    def __init__(self, crail: CRAIL, transitions: TensorDictReplayBuffer, make_replay: Callable[[], Buffers],
                 placement: Sequence[str | None], num_cpus: float = 1.0) -> None:
        try:
            import ray
            from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
        except ImportError as err:
            raise ImportError("learners on Ray need ray: pip install -e '.[ray]'.") from err
        if not ray.is_initialized():
            raise RuntimeError("learners on Ray need a Ray instance: call ray.init(...) first.")
        self.placement, self.num_cpus, self.transitions = list(placement), num_cpus, transitions
        self.cpus = ray.cluster_resources().get("CPU", 0.0)
        self._check_nodes(ray.nodes())
        self.here = ray.get_runtime_context().get_node_id()
        hub = ray.remote(num_cpus=0)(_Hub).options(scheduling_strategy=NodeAffinitySchedulingStrategy(self.here, soft=False))
        _RayEnd.__init__(self, hub.remote(make_replay, buffer_state(transitions), {n: _cpu_state(m) for n, m in crail.modules.items()},
                                          {n: m.num_updates for n, m in crail.modules.items()}))
        self.pending: Any = None
        self.workers: list[Any] = []

    def _check_nodes(self, nodes: list[dict]) -> None:
        """Every named resource is on a live node, whose CPUs are enough for the learners placed there."""
        alive = [n for n in nodes if n.get("Alive")]
        held = sorted({r for n in alive for r in n["Resources"] if ":" not in r and r not in STANDARD_RESOURCES})
        for name in dict.fromkeys(r for r in self.placement if r is not None):
            cpus = sum(n["Resources"].get("CPU", 0.0) for n in alive if name in n["Resources"])
            wanted = self.placement.count(name) * self.num_cpus
            if not any(name in n["Resources"] for n in alive):
                raise ValueError(f"no live node of the Ray cluster holds resource {name!r}, which placement asks for; the "
                                 f"nodes' custom resources: {held} (start a node with ray start --resources='{{\"{name}\": 1}}').")
            if wanted > cpus:
                raise ValueError(f"placement puts {self.placement.count(name)} learners of {self.num_cpus} CPU each on the "
                                 f"nodes with resource {name!r}, which have {cpus} CPUs in all: put those modules into fewer "
                                 "groups, or place some elsewhere.")

    def start_worker(self, target: Callable[..., None], args: Sequence[Any]) -> None:
        import ray

        if (len(self.workers) + 1) * self.num_cpus > self.cpus:  # it would wait for a CPU for ever
            raise ValueError(f"learner {len(self.workers) + 1} needs {self.num_cpus} CPU like the others, and the Ray "
                             f"cluster has {self.cpus} CPUs in all: put the modules into fewer groups.")
        name = self.placement[len(self.workers)]
        resources = {} if name is None else {name: PLACEMENT_AMOUNT}
        self.workers.append(ray.remote(num_cpus=self.num_cpus, max_retries=0, resources=resources)(target).remote(*args))

    def hub_node(self) -> str:
        """The node the hub runs on (this process's)."""
        import ray

        return ray.get(self.hub.__ray_call__.remote(lambda hub: ray.get_runtime_context().get_node_id()))


# ----------------------------------------------------------------------------- the main process's side
class AsyncLearners:
    """Trains the modules of ``crail`` in workers, each group on its own clock; ``crail`` acts with their
    latest published parameters.

    Until :meth:`start`, nothing runs and :meth:`extend` stores into ``transitions``. Then
    per collected batch: :meth:`extend` (store it), :meth:`allow` (raise the update ceiling),
    :meth:`pull` (act with the latest published parameters from now on). :meth:`close`
    stops the workers and loads their final states into ``crail``.

    Args:
        crail (CRAIL): the learner; its mixture is the behaviour policy of the main process.
        transitions, sequences: the two views of the replay storage (``make_replay_buffers``).

    Keyword Args:
        groups: which modules share a worker (:func:`resolve_groups`). Defaults to ``"approximator"``.
        sync_every (int): a learner publishes a module every this many updates of it. Defaults to 50.
        max_lag (int): a bound on how far the acting parameters trail the update ceiling: :meth:`pull`
            waits until every module has published a version of at least ``floor(allowance) - max_lag``
            updates (at least ``sync_every - 1``, since versions are published every ``sync_every``
            updates). Defaults to ``None``: no bound, the main process never waits for a learner.
        backend (str): ``"processes"`` (worker processes on this machine) or ``"ray"`` (Ray tasks
            of one CPU each; ``ray.init`` first). Defaults to ``"processes"``.
        make_replay (callable): with ``backend="ray"``, builds the replay host's views like
            ``transitions`` and ``sequences``.
        placement (sequence): with ``backend="ray"``, where each group's learner runs: one entry per
            group of ``groups`` (in the order :func:`resolve_groups` gives), the name of a Ray custom
            resource (the learner runs on a node that holds it) or ``None`` (anywhere); the hub then runs
            on this process's node. Defaults to ``None``: every learner and the hub wherever Ray puts them.
        threads (int): torch threads of each worker. Defaults to 1.
        seed (int): seeds the workers (worker ``i``: ``seed + i``). Defaults to 0.
        timeout (float): seconds to wait for the workers to start or to answer. Defaults to 600.
    """

    def __init__(
        self, crail: CRAIL, transitions: TensorDictReplayBuffer, sequences: TensorDictReplayBuffer, *,
        groups: str | Sequence[Sequence[str]] = "approximator", sync_every: int = 50, backend: str = "processes",
        make_replay: Callable[[], Buffers] | None = None, placement: Sequence[str | None] | None = None, threads: int = 1,
        seed: int = 0, timeout: float = 600.0, max_lag: int | None = None,
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"Unknown backend {backend!r}; valid backends: {list(BACKENDS)}.")
        if backend == "ray" and make_replay is None:
            raise ValueError("backend='ray' needs make_replay, which builds the replay host's views.")
        if isinstance(sync_every, bool) or not isinstance(sync_every, int) or sync_every < 1:
            raise ValueError(f"sync_every must be a positive integer, got {sync_every!r}.")
        if max_lag is not None and (isinstance(max_lag, bool) or not isinstance(max_lag, int) or max_lag < sync_every - 1):
            raise ValueError(f"max_lag must be None (no bound) or an integer >= sync_every - 1 = {sync_every - 1} (a "
                             f"module publishes every sync_every={sync_every} updates), got {max_lag!r}.")
        self.crail, self.transitions, self.sequences = crail, transitions, sequences
        self.groups = resolve_groups({n: approximator(m) for n, m in crail.modules.items()}, groups)
        check_placement(self.groups, placement)
        if placement is not None and backend != "ray":
            raise ValueError(f"placement={list(placement)!r} chooses Ray nodes; it needs backend='ray', got {backend!r}.")
        self.placement = None if placement is None else list(placement)
        self.nodes: dict[int, str | None] = {}  # worker -> the Ray node it runs on, from its ready report
        self.sync_every, self.max_lag, self.backend, self.make_replay = sync_every, max_lag, backend, make_replay
        self.threads, self.seed, self.timeout = threads, seed, timeout
        self.versions = {n: m.num_updates for n, m in crail.modules.items()}  # the versions the mixture acts with
        self.transport: SharedMemoryTransport | RayTransport | None = None
        self.control = Control(0.0, False, False, 0)
        self._logs: dict[str, list[dict[str, float]]] = {}
        self._answers: dict[tuple[str, int], dict[str, bytes]] = {}

    @property
    def started(self) -> bool:
        return self.transport is not None

    def start(self, allowance: float = 0.0) -> None:
        """Starts one worker per group from ``crail``'s current state; returns once every one is ready."""
        if self.transport is not None:
            raise RuntimeError("the learners have started already.")
        if self.backend == "processes":
            self.transport = SharedMemoryTransport(self.crail, self.transitions, self.sequences)
        else:
            assert self.make_replay is not None
            if self.placement is None:
                self.transport = RayTransport(self.crail, self.transitions, self.make_replay)
            else:
                self.transport = PlacedRayTransport(self.crail, self.transitions, self.make_replay, self.placement)
        self.allow(allowance)
        buf = io.BytesIO()
        torch.save(self.crail, buf)
        blob = buf.getvalue()
        for i, group in enumerate(self.groups):
            self.transport.start_worker(run_learner, (i, blob, group, self.transport.learner_end(), self.sync_every,
                                                      self.seed + i, self.threads))
        self._wait("ready")

    def extend(self, data: TensorDictBase) -> None:
        """Stores a batch where the learners sample it."""
        if self.transport is None:
            self.transitions.extend(data)
        else:
            self.transport.extend(data)

    def allow(self, allowance: float) -> None:
        """Each module may make updates until it has made ``floor(allowance)`` (the synchronous loop's count)."""
        self._set(self.control._replace(allowance=float(allowance)))

    def pause(self) -> None:
        """No update starts until :meth:`resume` (an update under way finishes)."""
        self._set(self.control._replace(paused=True))

    def resume(self) -> None:
        self._set(self.control._replace(paused=False))

    def pull(self) -> dict[str, dict[str, float]]:
        """Loads the latest published state of every module into ``crail``; returns, per module published
        since the last pull, the mean of each scalar loss term over its updates since then. With
        ``max_lag``, first waits until every module has published ``floor(allowance) - max_lag`` updates
        (not while paused: no update starts then)."""
        self._drain()
        if self.transport is not None:
            self.transport.pull(self.crail, self.versions)
            if self.max_lag is not None and not self.control.paused:
                self._wait_versions(math.floor(self.control.allowance) - self.max_lag)
        logs, self._logs = self._logs, {}
        out: dict[str, dict[str, float]] = {}
        for name, rows in logs.items():
            values: dict[str, list[float]] = {}
            for row in rows:
                for k, v in row.items():
                    values.setdefault(k, []).append(v)
            out[name] = {k: sum(v) / len(v) for k, v in values.items()}
        return out

    def acting_versions(self, batch_size: torch.Size | Sequence[int], acted: bool = True) -> torch.Tensor:
        """:data:`VERSION_KEY` for a batch: the versions the mixture acts with, ``[*batch_size, M]`` (``-1``
        where the mixture did not act, e.g. random warm-up frames)."""
        versions = torch.tensor(list(self.versions.values()) if acted else [-1] * len(self.versions), dtype=torch.long)
        return versions.expand(*batch_size, len(self.versions)).clone()

    def state_dict(self) -> dict:
        """The learner's state as :meth:`CRAIL.state_dict`, with every module's live state (parameters,
        optimiser, update count) from its worker."""
        state = self.crail.state_dict()
        if self.transport is not None:
            self._set(self.control._replace(request=self.control.request + 1))
            answers = self._wait(("state", self.control.request))
            state["modules"] = {n: s for blob in answers.values() for n, s in _unpack(blob).items()}
        return state

    def close(self) -> None:
        """Stops the workers and loads their final states (every module's parameters, optimiser and update
        count) into ``crail``."""
        if self.transport is None:
            return
        self._set(self.control._replace(stop=True))
        try:
            answers = self._wait("final")
        finally:
            self.transport.close(self.timeout)
            self.transport = None
        for blob in answers.values():
            for name, state in _unpack(blob).items():
                self.crail.modules[name].load_state_dict(state)
                self.versions[name] = self.crail.modules[name].num_updates

    def terminate(self, grace: float = 10.0) -> None:
        """Ends the workers after an error in the main process: those that have not stopped within ``grace``
        seconds are killed."""
        if self.transport is not None:
            self._set(self.control._replace(stop=True))
            self.transport.close(grace)
            self.transport = None

    # ------------------------------------------------------------------ internals
    def _set(self, control: Control) -> None:
        self.control = control
        if self.transport is not None:
            self.transport.set_control(control)

    def _drain(self) -> None:
        """Sorts the workers' reports; raises :class:`LearnerError` for a failed worker."""
        assert self.transport is not None or not self._answers
        if self.transport is None:
            return
        failed = self.transport.failed_workers()
        reports: list[Report] = self.transport.take_reports()  # after: a failed worker's error report is in
        for item in reports:
            kind = item[0]
            if kind == "error":
                raise LearnerError(f"the learner of modules {self.groups[item[1]]}{self._where(item[1])} failed:\n{item[2]}")
            if kind == "logs":
                self._logs.setdefault(item[1], []).append(item[3])
            elif kind == "ready":
                self._answers.setdefault(("ready", 0), {})[str(item[1])] = b""
                self.nodes[item[1]] = item[2]
            elif kind == "state":
                self._answers.setdefault(("state", item[2]), {})[str(item[1])] = item[3]
            elif kind == "final":
                self._answers.setdefault(("final", 0), {})[str(item[1])] = item[2]
        if failed:
            i, how = next(iter(failed.items()))
            raise LearnerError(f"the learner of modules {self.groups[i]}{self._where(i)} stopped: {how}.")

    def _wait_versions(self, least: int) -> None:
        """Pulls until every module acts with a version of at least ``least`` updates."""
        assert self.transport is not None
        deadline = time.monotonic() + self.timeout
        while any(v < least for v in self.versions.values()):
            if time.monotonic() > deadline:
                behind = {n: v for n, v in self.versions.items() if v < least}
                raise LearnerError(f"the modules {behind} (name: published version) did not reach version {least} "
                                   f"(the ceiling {math.floor(self.control.allowance)} minus max_lag={self.max_lag}) "
                                   f"within {self.timeout} s.")
            time.sleep(IDLE_SECONDS)
            self._drain()
            self.transport.pull(self.crail, self.versions)

    def _where(self, worker: int) -> str:
        """Where a learner ran, for its error: its Ray node, the resource that placed it there and every
        group that was on that node (nothing for worker processes, or before the learner was ready)."""
        node = self.nodes.get(worker)
        if node is None:
            return ""
        placed = "" if self.placement is None or self.placement[worker] is None else f", placed by resource {self.placement[worker]!r}"
        there = [self.groups[i] for i, n in self.nodes.items() if n == node]
        return f" on Ray node {node}{placed} (the modules on that node: {there})"

    def _wait(self, what: str | tuple[str, int]) -> dict[str, bytes]:
        """Every worker's answer ``what`` (``"ready"``, ``"final"`` or ``("state", request)``), by worker."""
        key = (what, 0) if isinstance(what, str) else what
        deadline = time.monotonic() + self.timeout
        while len(self._answers.get(key, {})) < len(self.groups):
            self._drain()
            if time.monotonic() > deadline:
                missing = [self.groups[i] for i in range(len(self.groups)) if str(i) not in self._answers.get(key, {})]
                raise LearnerError(f"the learners of modules {missing} did not answer {key[0]!r} within {self.timeout} s.")
            time.sleep(0.005)
        return self._answers.pop(key)
