"""When to change the set of modules: the paper's section 5, from the selection probabilities of Eq. 1.

"A simple module with a low probability for a long time is replaced by a more complex one": a module
whose mean mixing weight stayed below ``retire_below`` over the last ``window_frames`` frames (and that
has been in the mixture at least that long) is retired, and the next module of ``queue`` takes its
place. With the queue empty, a module is retired only while more than ``min_modules`` remain.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from statistics import mean
from typing import Mapping, NamedTuple, Sequence

from crail_torchrl.learner.module_factory import module_name

__all__ = ["ModuleChange", "ModuleSchedule"]


class ModuleChange(NamedTuple):
    """One change of the set: at ``frame``, ``change`` (``"retire"`` or ``"add"``) of ``module``, and why."""

    frame: int
    change: str
    module: str
    reason: str


@dataclass
class ModuleSchedule:
    """Retire a module whose weight stayed low, add the next one of a queue (module docstring).

    Feed it the mean weight of every module of each collected batch (:meth:`observe`); :meth:`decide`
    returns at most one retirement and its replacement, and does not apply them
    (``CRAIL.retire_module``, ``CRAIL.add_module``). Its state (:meth:`state_dict`) goes into the run's
    checkpoint.

    Args:
        queue (sequence of str): module descriptions to add, in order (``"sac2-nn256"``).
        retire_below (float): the weight below which, on average over the window, a module retires.
        window_frames (int): the window, in frames; a module is judged once it has been in the mixture
            this long.
        min_modules (int): with the queue empty, retire only while more than this many modules remain.
    """

    queue: Sequence[str]
    retire_below: float
    window_frames: int
    min_modules: int = 1
    position: int = 0  # the next module of the queue
    joined: dict[str, int] = field(default_factory=dict)  # module -> the frame it joined the mixture
    history: dict[str, list[tuple[int, float]]] = field(default_factory=dict)  # (frame, mean weight) in the window

    def __post_init__(self) -> None:
        self.queue = list(self.queue)
        for description in self.queue:
            module_name(description)  # a ValueError naming the bad description and the valid ones
        names = [module_name(d) for d in self.queue]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"the queue lists {twice} twice; give two modules of one kind labels of their own.")
        if not 0 < self.retire_below < 1:
            raise ValueError(f"retire_below must be a weight in (0, 1), got {self.retire_below!r}.")
        for key in ("window_frames", "min_modules"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{key} must be an integer >= 1, got {value!r}.")

    def check_against(self, modules: Sequence[str]) -> None:
        """A queued module may not share a name with a module of the first set."""
        clash = sorted({module_name(d) for d in self.queue} & set(modules))
        if clash:
            raise ValueError(f"queued modules {clash} are already in the mixture {list(modules)}; give the queued "
                             f"ones labels of their own ('<algorithm>-<approximator>:<label>').")

    @property
    def remaining(self) -> list[str]:
        return list(self.queue[self.position:])

    def observe(self, frame: int, weights: Mapping[str, float]) -> None:
        """The mean weight of every module over one batch, logged at ``frame``."""
        for name, weight in weights.items():
            self.joined.setdefault(name, frame)
            kept = [(f, w) for f, w in self.history.get(name, []) if f > frame - self.window_frames]
            self.history[name] = [*kept, (frame, float(weight))]

    def decide(self, frame: int, modules: Sequence[str]) -> list[ModuleChange]:
        """The changes due at ``frame`` for the current ``modules``: none, a retirement, or a retirement and
        the next queued module in its place."""
        judged = {n: mean(w for _, w in self.history[n]) for n in modules
                  if n in self.history and frame - self.joined.get(n, frame) >= self.window_frames}
        low = {n: w for n, w in judged.items() if w < self.retire_below}
        if not low or (not self.remaining and len(modules) <= self.min_modules):
            return []
        name = min(low, key=low.__getitem__)
        changes = [ModuleChange(frame, "retire", name, f"mean weight {low[name]:.4f} < {self.retire_below} over the "
                                                        f"last {self.window_frames} frames")]
        if self.remaining:
            added = self.remaining[0]
            self.position += 1
            changes.append(ModuleChange(frame, "add", added, f"next in the queue, in place of {name}"))
            self.joined[module_name(added)] = frame
        self.history.pop(name, None)
        return changes

    def state_dict(self) -> dict:
        return {"position": self.position, "joined": dict(self.joined),
                "history": {n: [list(p) for p in h] for n, h in self.history.items()}}

    def load_state_dict(self, state: Mapping) -> None:
        self.position = int(state["position"])
        self.joined = {n: int(f) for n, f in state["joined"].items()}
        self.history = {n: [(int(f), float(w)) for f, w in h] for n, h in state["history"].items()}
