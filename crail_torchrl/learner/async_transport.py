"""How asynchronous module learners and the collector share replay data, parameters and control.

One interface, two transports:

- :class:`SharedMemoryTransport`: worker processes on this machine
  (``torch.multiprocessing``, forked from a server process). The replay storage of the main
  process and every module's latest published loss state live in shared
  memory; a lock guards each.
- :class:`RayTransport`: Ray tasks on any node of a Ray cluster. One hub actor
  holds a replica of the replay data (the main process keeps its own copy,
  which it checkpoints), the published states, the versions, the control
  values and the learners' reports.

Both carry the same things. **Published states**: each module's whole loss
``state_dict`` (its networks, targets and entropy temperature), with its
version, the module's update count when it was published. **Control**: the
update ceiling (each module may have made at most ``floor(allowance)``
updates), a pause flag, a stop flag and the latest state request.
**Reports** from the learners: ``("ready", worker)``, ``("logs", module,
version, {term: mean})``, ``("state", worker, request, bytes)``,
``("final", worker, bytes)`` and ``("error", worker, traceback)``.
"""
from __future__ import annotations

import gc
import multiprocessing
import queue
from typing import Any, Callable, Mapping, NamedTuple, Protocol, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import TensorDictReplayBuffer

from crail_torchrl.learner.buffers import sample_sequences
from crail_torchrl.learner.checkpoint import buffer_state, load_buffer_state
from crail_torchrl.learner.crail import CRAIL
from crail_torchrl.learner.module import LearningModule

__all__ = ["Control", "LearnerEnd", "RayTransport", "Report", "SharedMemoryTransport"]

Report = tuple[Any, ...]
Buffers = tuple[TensorDictReplayBuffer, TensorDictReplayBuffer]


class Control(NamedTuple):
    """What the main process tells the learners."""

    allowance: float  # each module may have made at most floor(allowance) updates
    paused: bool  # no new update starts while set
    stop: bool  # publish, report the final state and return
    request: int  # the latest state request; each learner answers every request once


class LearnerEnd(Protocol):
    """The side of a transport that a learner uses."""

    def sample(self, data: str) -> TensorDictBase | None:
        """A batch of ``"transitions"`` or ``"sequences"``, or ``None`` while the data cannot serve one."""
        ...

    def publish(self, module: LearningModule) -> None:
        """Makes ``module``'s loss state the latest published one, at version ``module.num_updates``."""
        ...

    def pull(self, crail: CRAIL, have: dict[str, int]) -> list[str]:
        """Loads into ``crail`` every module of ``have`` whose published version differs from the one held."""
        ...

    def control(self) -> Control: ...

    def report(self, item: Report) -> None: ...

    def parent_alive(self) -> bool:
        """Whether the main process still runs (a learner whose main process died stops)."""
        ...


def _cpu_state(module: LearningModule) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.loss.state_dict().items()}


def _load(crail: CRAIL, name: str, version: int, state: Mapping[str, torch.Tensor]) -> None:
    module = crail.modules[name]
    module.loss.load_state_dict(state)
    module.num_updates = version


# ----------------------------------------------------------------------------- processes
class SharedMemoryTransport:
    """Worker processes on this machine, sharing the main process's replay storage and published states.

    The replay buffers are the main process's own: torchrl puts their storage
    in shared memory when they are sent to a worker process, so the workers
    sample what the main process stores. Every key a later batch writes must
    already be in the storage when the workers start (a key added afterwards
    would exist in the main process only): :meth:`extend` refuses a batch
    with a new key.

    Args:
        crail (CRAIL): the learner, whose modules' states are published first.
        transitions, sequences: the two views of one storage (``make_replay_buffers``), holding data.
    """

    def __init__(self, crail: CRAIL, transitions: TensorDictReplayBuffer, sequences: TensorDictReplayBuffer) -> None:
        if len(transitions) == 0:
            raise ValueError("the shared replay storage must hold data before the learners start (its keys are fixed then).")
        # workers fork from a server process that imports the library once (a spawned process imports
        # torch and torchrl again, 5 to 15 s each here); the server runs no torch op, so no thread pool is forked
        context = torch.multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(["__main__", "crail_torchrl.learner.async_learners"])
        self.transitions, self.sequences = transitions, sequences
        self.keys = set(transitions.storage[0:1].keys(True, True))
        self.names = list(crail.modules)
        self.states = {n: {k: v.share_memory_() for k, v in _cpu_state(m).items()} for n, m in crail.modules.items()}
        self.versions = torch.tensor([m.num_updates for m in crail.modules.values()], dtype=torch.long).share_memory_()
        self.flags = torch.zeros(4, dtype=torch.float64).share_memory_()  # the fields of Control
        self.data_lock, self.state_lock = context.Lock(), context.Lock()
        self.reports: Any = context.Queue()
        self.context = context
        self.workers: list[Any] = []

    def __getstate__(self) -> dict[str, Any]:
        """What a worker receives: the shared data, states, locks and queue, not the main process's worker handles."""
        return {k: v for k, v in self.__dict__.items() if k not in ("context", "workers")}

    # the learners' side
    def sample(self, data: str) -> TensorDictBase | None:
        with self.data_lock:
            return self.transitions.sample() if data == "transitions" else sample_sequences(self.sequences)

    def publish(self, module: LearningModule) -> None:
        shared = self.states[module.name]
        with self.state_lock:
            for k, v in module.loss.state_dict().items():
                shared[k].copy_(v)
            self.versions[self.names.index(module.name)] = module.num_updates

    def pull(self, crail: CRAIL, have: dict[str, int]) -> list[str]:
        new = []
        with self.state_lock:
            for name in have:
                version = int(self.versions[self.names.index(name)])
                if version != have[name]:
                    _load(crail, name, version, self.states[name])
                    have[name] = version
                    new.append(name)
        return new

    def control(self) -> Control:
        allowance, paused, stop, request = self.flags.tolist()
        return Control(allowance, bool(paused), bool(stop), int(request))

    def report(self, item: Report) -> None:
        self.reports.put(item)

    def parent_alive(self) -> bool:
        parent = multiprocessing.parent_process()
        return parent is None or parent.is_alive()

    def learner_end(self) -> SharedMemoryTransport:
        return self

    # the main process's side
    def extend(self, data: TensorDictBase) -> None:
        new = set(data.keys(True, True)) - self.keys
        if new:
            raise ValueError(
                f"a batch holds keys {sorted(map(str, new))} that the shared replay storage did not hold when the learners "
                "started; the learner processes would never see them. Start the learners after a batch with every key."
            )
        with self.data_lock:
            self.transitions.extend(data)

    def set_control(self, control: Control) -> None:
        self.flags.copy_(torch.tensor([control.allowance, control.paused, control.stop, control.request], dtype=torch.float64))

    def take_reports(self) -> list[Report]:
        out = []
        while True:
            try:
                out.append(self.reports.get_nowait())
            except queue.Empty:
                return out

    def start_worker(self, target: Callable[..., None], args: Sequence[Any]) -> None:
        worker = self.context.Process(target=target, args=tuple(args), daemon=True, name=f"crail-learner-{len(self.workers)}")
        worker.start()
        self.workers.append(worker)

    def failed_workers(self) -> dict[int, str]:
        """Workers that ended with an error, and how."""
        return {i: f"its process exited with code {w.exitcode}" for i, w in enumerate(self.workers)
                if w.exitcode not in (None, 0)}

    def close(self, timeout: float) -> None:
        for worker in self.workers:
            worker.join(timeout)
            if worker.is_alive():
                worker.kill()
                worker.join()
        self.reports.close()
        self.reports.join_thread()


# ----------------------------------------------------------------------------- Ray
class _Hub:
    """The Ray actor the learners share: a replica of the replay data (both views of one storage, as in the
    main process; torchrl's ``RayReplayBuffer`` hosts one sampler per storage), the published states and
    versions, the control values and the reports."""

    def __init__(self, make_replay: Callable[[], Buffers], data: Mapping[str, Any], states: dict[str, dict[str, torch.Tensor]],
                 versions: dict[str, int]) -> None:
        self.transitions, self.sequences = make_replay()
        load_buffer_state(self.transitions, data)
        self.states, self.versions = states, versions
        self.flags = Control(0.0, False, False, 0)
        self.reports: list[Report] = []

    def extend(self, data: TensorDictBase) -> None:
        self.transitions.extend(data)

    def sample(self, data: str) -> TensorDictBase | None:
        return self.transitions.sample() if data == "transitions" else sample_sequences(self.sequences)

    def publish(self, name: str, version: int, state: dict[str, torch.Tensor]) -> None:
        self.states[name], self.versions[name] = state, version

    def pull(self, have: dict[str, int]) -> dict[str, tuple[int, dict[str, torch.Tensor]]]:
        return {n: (self.versions[n], self.states[n]) for n, v in have.items() if self.versions[n] != v}

    def control(self) -> Control:
        return self.flags

    def set_control(self, control: Control) -> None:
        self.flags = control

    def report(self, item: Report) -> None:
        self.reports.append(item)

    def take_reports(self) -> list[Report]:
        out, self.reports = self.reports, []
        return out

    def close(self) -> None:
        """Frees the replica before the actor ends (its storage's locks unregister while their tracker runs)."""
        del self.transitions, self.sequences
        gc.collect()


class _RayEnd:
    """The learners' side of :class:`RayTransport`: the handle of its hub actor."""

    def __init__(self, hub: Any) -> None:
        self.hub = hub

    def sample(self, data: str) -> TensorDictBase | None:
        import ray

        return ray.get(self.hub.sample.remote(data))

    def publish(self, module: LearningModule) -> None:
        self.hub.publish.remote(module.name, module.num_updates, _cpu_state(module))

    def pull(self, crail: CRAIL, have: dict[str, int]) -> list[str]:
        import ray

        if not have:
            return []
        new = ray.get(self.hub.pull.remote(dict(have)))
        for name, (version, state) in new.items():
            _load(crail, name, version, state)
            have[name] = version
        return list(new)

    def control(self) -> Control:
        import ray

        return ray.get(self.hub.control.remote())

    def report(self, item: Report) -> None:
        self.hub.report.remote(item)

    def parent_alive(self) -> bool:
        return True  # Ray ends the tasks of a driver that died


class RayTransport(_RayEnd):
    """Ray tasks on a Ray cluster (``ray.init`` must have been called), around one hub actor.

    Args:
        crail (CRAIL): the learner, whose modules' states are published first.
        transitions: the main process's transitions view; its stored data seeds the hub's replica.
        make_replay (callable): builds the hub's two views, like the main process's
            (``functools.partial(make_replay_buffers, ...)``).
        num_cpus (float): the CPUs each learner task reserves. Defaults to 1.
    """

    def __init__(self, crail: CRAIL, transitions: TensorDictReplayBuffer, make_replay: Callable[[], Buffers],
                 num_cpus: float = 1.0) -> None:
        try:
            import ray
        except ImportError as err:
            raise ImportError("learners on Ray need ray: pip install -e '.[ray]'.") from err
        if not ray.is_initialized():
            raise RuntimeError("learners on Ray need a Ray instance: call ray.init(...) first.")
        self.transitions, self.num_cpus = transitions, num_cpus
        self.cpus = ray.cluster_resources().get("CPU", 0.0)
        super().__init__(ray.remote(num_cpus=0)(_Hub).remote(
            make_replay, buffer_state(transitions), {n: _cpu_state(m) for n, m in crail.modules.items()},
            {n: m.num_updates for n, m in crail.modules.items()}))
        self.pending: Any = None  # the latest extend in flight
        self.workers: list[Any] = []

    def learner_end(self) -> _RayEnd:
        return _RayEnd(self.hub)

    def extend(self, data: TensorDictBase) -> None:
        """Stores ``data`` in the main process's buffer and sends it to the hub (at most one batch in flight)."""
        import ray

        self.transitions.extend(data)
        if self.pending is not None:
            ray.get(self.pending)
        self.pending = self.hub.extend.remote(data)

    def set_control(self, control: Control) -> None:
        self.hub.set_control.remote(control)

    def take_reports(self) -> list[Report]:
        import ray

        return ray.get(self.hub.take_reports.remote())

    def start_worker(self, target: Callable[..., None], args: Sequence[Any]) -> None:
        import ray

        if (len(self.workers) + 1) * self.num_cpus > self.cpus:  # it would wait for a CPU for ever
            raise ValueError(f"learner {len(self.workers) + 1} needs {self.num_cpus} CPU like the others, and the Ray "
                             f"cluster has {self.cpus} CPUs in all: put the modules into fewer groups.")
        self.workers.append(ray.remote(num_cpus=self.num_cpus, max_retries=0)(target).remote(*args))

    def failed_workers(self) -> dict[int, str]:
        import ray

        if not self.workers:
            return {}
        done, _ = ray.wait(self.workers, num_returns=len(self.workers), timeout=0)
        out = {}
        for ref in done:
            try:
                ray.get(ref)
            except Exception as err:  # a Ray task error wraps the learner's own
                out[self.workers.index(ref)] = f"its Ray task failed ({type(err).__name__}: {err})"
        return out

    def close(self, timeout: float) -> None:
        import ray

        running: list[Any] = []
        if self.workers:
            _, running = ray.wait(self.workers, num_returns=len(self.workers), timeout=timeout)
        for ref in running:  # only these: cancelling a task that has returned can abort this process (Ray 2.61)
            ray.cancel(ref, force=True)
        ray.get(self.hub.close.remote())
        ray.kill(self.hub)
