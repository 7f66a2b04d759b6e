"""Every place where this package steps around ``nn.Module``'s own bookkeeping, or relies on a layout of
torchrl's, in one file, each with why it is needed. ``tests/test_compat.py`` checks each against the
installed torch and torchrl, so a release that changes one of them fails there first.

- :func:`set_unregistered` / :func:`get_unregistered` / :func:`pop_unregistered`: an attribute that
  ``nn.Module.__setattr__`` must not register. Assigning an ``nn.Module`` to a module's attribute makes
  it a child: its parameters join ``parameters()`` (so an optimiser over them trains them) and
  ``state_dict()``. The mixture's components (owned by their losses) and a wrapper's loss belong
  elsewhere and must be references only. A flag read on the hot path (``bc_active``) lives there too: a plain Python bool,
  read without a device sync.
- :class:`AssignmentHook`: ``loss.bc_coef = 0.05`` must keep the hot-path flag ``bc_active`` (a
  Python bool) in step with the registered buffer, and check the value; ``nn.Module.__setattr__``
  handles buffers and modules before a class property's setter is ever called, so a
  ``__setattr__`` override is the one way in.
- :class:`ApplyHook`: a loss that binds its online networks to its parameter tensors must rebind after
  ``.to`` / ``.cuda`` / ``.double``, which all go through ``nn.Module._apply`` and replace the tensors.
- :func:`functional_networks`: torchrl's ``LossModule.convert_to_functional`` keeps the network a
  user passed as a plain attribute ``<name>`` and its parameters in ``<name>_params`` (and
  ``target_<name>_params``), both ``TensorDictParams``. Code that must reach every copy of a network's
  tensors (fitting an RBF's input scaling) relies on that layout.
- :func:`own_code`: ``torch.compile`` caches compiled graphs by code object, which every instance of a
  class shares: six learning modules would recompile each other's graphs until dynamo's recompile
  limit (8), after which it runs eagerly without a word. A copy of the code object per instance gives
  each its own cache.
"""
from __future__ import annotations

import types
from typing import Any, Callable, Iterator

from torch import nn

__all__ = ["ApplyHook", "AssignmentHook", "functional_networks", "get_unregistered", "own_code", "pop_unregistered",
           "set_unregistered"]


def set_unregistered(module: nn.Module, name: str, value: Any) -> None:
    """``module.<name> = value`` without registering ``value`` (a module, a tensor) as a child or buffer."""
    module.__dict__[name] = value


def get_unregistered(module: nn.Module, name: str, default: Any = None) -> Any:
    """What :func:`set_unregistered` stored under ``name`` (``default`` when nothing was)."""
    return module.__dict__.get(name, default)


def pop_unregistered(module: nn.Module, name: str) -> Any:
    """Removes what :func:`set_unregistered` stored under ``name`` (``None`` when nothing was)."""
    return module.__dict__.pop(name, None)


class AssignmentHook(nn.Module):
    """Routes ``module.<name> = value`` through :meth:`_assign` first. It returns ``(handled, value)``:
    when ``handled``, ``nn.Module``'s own ``__setattr__`` is skipped; otherwise it stores ``value`` (which
    ``_assign`` may have checked or converted)."""

    def _assign(self, name: str, value: Any) -> tuple[bool, Any]:
        return False, value

    def __setattr__(self, name: str, value: Any) -> None:
        handled, value = self._assign(name, value)
        if not handled:
            super().__setattr__(name, value)


class ApplyHook(nn.Module):
    """Calls :meth:`_before_apply` before ``nn.Module._apply`` (``.to``, ``.cuda``, ``.double``, ...)."""

    def _before_apply(self) -> None:
        pass

    def _apply(self, *args: Any, **kwargs: Any) -> Any:
        self._before_apply()
        return super()._apply(*args, **kwargs)


def functional_networks(loss: nn.Module) -> Iterator[tuple[str, nn.Module, list[Any]]]:
    """``(name, network, [params, target params])`` of every network of a torchrl ``LossModule`` that
    ``convert_to_functional`` converted (nothing for other modules). The network object holds stale
    copies of the tensors; the parameter tensordicts hold the ones the loss trains."""
    for name, net in vars(loss).items():
        if not isinstance(net, nn.Module):
            continue
        params = loss._modules.get(f"{name}_params")
        if params is None:
            continue
        target = loss._modules.get(f"target_{name}_params")
        yield name, net, [params] if target is None else [params, target]


def own_code(method: Any) -> Callable[..., Any]:
    """A bound method whose function has a code object of its own (equal code, a distinct object)."""
    f = method.__func__
    copy = types.FunctionType(f.__code__.replace(), f.__globals__, f.__name__, f.__defaults__, f.__closure__)
    return types.MethodType(copy, method.__self__)
