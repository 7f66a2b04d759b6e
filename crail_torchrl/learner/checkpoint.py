"""Checkpoint folders that survive a kill at any moment.

A checkpoint is a folder of ``torch.save`` files plus a ``manifest.json``
(each file's size and SHA-256), written last. :func:`save_checkpoint`
writes ``<name>.tmp/``, renames the current ``<name>/`` to ``<name>.old/``,
renames ``<name>.tmp/`` to ``<name>/`` and deletes ``<name>.old/``. A kill
between any two steps leaves one of these states, and :func:`recover_checkpoint`
picks the newest complete folder of each:

====================================  =========================================
on disk after the kill                 the checkpoint used
====================================  =========================================
``tmp`` (incomplete) [+ ``<name>``]    ``<name>`` (the previous one)
``<name>.old`` + ``tmp`` (complete)    ``tmp``: it is newer and complete
``<name>.old`` + ``tmp`` (incomplete)  ``<name>.old``
``<name>.old`` + ``<name>``            ``<name>``
====================================  =========================================

:func:`load_checkpoint_files` checks every file against the manifest and
raises a :class:`CheckpointError` that names the file and the cause.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any, Mapping

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer

__all__ = [
    "CheckpointError",
    "buffer_state",
    "checkpoint_info",
    "find_checkpoint",
    "load_buffer_state",
    "load_checkpoint_files",
    "recover_checkpoint",
    "save_checkpoint",
]

MANIFEST = "manifest.json"


class CheckpointError(RuntimeError):
    """A checkpoint file that cannot be read: ``path`` names it, ``cause`` says why."""

    def __init__(self, path: Path, cause: str):
        self.path, self.cause = Path(path), cause
        folder = self.path.parent
        super().__init__(
            f"cannot resume from {self.path}: {cause}. Nothing was changed or deleted. Restore the file from a "
            f"copy, or delete {folder} to restart the run from frame 0 (or choose another run_dir=)."
        )


def _paths(directory: str | Path) -> tuple[Path, Path, Path]:
    directory = Path(directory)
    return directory, directory.with_name(directory.name + ".tmp"), directory.with_name(directory.name + ".old")


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _complete(folder: Path) -> bool:
    """Whether ``folder`` holds a manifest and every file it lists, at the listed size."""
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
        return all((folder / name).stat().st_size == entry["bytes"] for name, entry in manifest["files"].items())
    except (OSError, ValueError, KeyError, TypeError):
        return False


def save_checkpoint(directory: str | Path, files: Mapping[str, Any], info: Mapping[str, Any] | None = None) -> dict[str, int]:
    """Writes ``files`` (name -> object for ``torch.save``) as the checkpoint folder ``directory``.

    ``info`` (JSON values, e.g. the frame count) goes into the manifest, where
    :func:`checkpoint_info` reads it without loading the files.

    A complete new folder replaces the old one; a kill at any step leaves a
    state that :func:`recover_checkpoint` resolves without loss (see the module docstring).

    Returns:
        name -> bytes written, manifest included.
    """
    final, tmp, old = _paths(directory)
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    entries: dict[str, dict[str, Any]] = {}
    for name, obj in files.items():
        torch.save(obj, tmp / name)
        _fsync(tmp / name)
        entries[name] = {"bytes": (tmp / name).stat().st_size, "sha256": _sha256(tmp / name)}
    (tmp / MANIFEST).write_text(json.dumps({"files": entries, "info": dict(info or {})}, indent=1))  # last: marks the folder complete
    _fsync(tmp / MANIFEST)
    _fsync(tmp)
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)  # an older one, left by a kill after the second rename
        final.rename(old)
    tmp.rename(final)
    _fsync(final.parent)
    shutil.rmtree(old, ignore_errors=True)
    return {**{n: e["bytes"] for n, e in entries.items()}, MANIFEST: (final / MANIFEST).stat().st_size}


def checkpoint_info(folder: str | Path) -> dict[str, Any]:
    """The ``info`` that :func:`save_checkpoint` stored in ``folder``'s manifest (``{}`` if none)."""
    try:
        return dict(json.loads((Path(folder) / MANIFEST).read_text()).get("info", {}))
    except (OSError, ValueError, TypeError, AttributeError):
        return {}


def find_checkpoint(directory: str | Path) -> tuple[Path | None, str]:
    """The folder that :func:`recover_checkpoint` would restore, and why; changes nothing.

    Returns:
        ``(folder or None, reason)``; ``folder`` is ``directory``, its ``.tmp`` or its ``.old``.
    """
    final, tmp, old = _paths(directory)
    if final.exists():
        return final, "the latest checkpoint"
    if tmp.exists() and _complete(tmp):
        return tmp, "a complete checkpoint whose final rename was interrupted"
    if old.exists():
        return old, "the previous checkpoint (the write of the next one was interrupted)"
    return None, "no checkpoint"


def recover_checkpoint(directory: str | Path) -> Path | None:
    """Puts the newest complete checkpoint at ``directory`` and removes the leftovers of an interrupted write.

    Returns:
        ``directory`` when a checkpoint exists (after recovery), else ``None``.
    """
    final, tmp, old = _paths(directory)
    found, _ = find_checkpoint(directory)
    if found is not None and found != final:
        found.rename(final)
    for leftover in (tmp, old):
        shutil.rmtree(leftover, ignore_errors=True)
    return final if found is not None else None


def load_checkpoint_files(directory: str | Path, names: tuple[str, ...]) -> dict[str, Any]:
    """``torch.load`` of each file of ``names`` in ``directory``, checked against the manifest first.

    A folder without a manifest (written before manifests existed) is loaded unchecked.

    Raises:
        CheckpointError: naming the file and the cause (missing, truncated, altered, unreadable).
    """
    folder = Path(directory)
    manifest = None
    if (folder / MANIFEST).exists():
        try:
            manifest = json.loads((folder / MANIFEST).read_text())["files"]
        except (ValueError, KeyError, TypeError) as err:
            raise CheckpointError(folder / MANIFEST, f"unreadable manifest ({type(err).__name__}: {err})") from err
    out = {}
    for name in names:
        path = folder / name
        if not path.exists():
            raise CheckpointError(path, "the file is missing")
        if manifest is not None:
            entry = manifest.get(name)
            if entry is None:
                raise CheckpointError(path, f"the manifest does not list it (it lists {sorted(manifest)})")
            size = path.stat().st_size
            if size != entry["bytes"]:
                raise CheckpointError(path, f"it holds {size} bytes, {entry['bytes']} were written: truncated or overwritten")
            if _sha256(path) != entry["sha256"]:
                raise CheckpointError(path, "its SHA-256 differs from the one written: the file was altered")
        try:
            out[name] = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as err:  # unpickling errors have no common base class
            raise CheckpointError(path, f"torch.load failed ({type(err).__name__}: {err})") from err
    return out


def buffer_state(buffer: ReplayBuffer) -> dict[str, Any]:
    """The filled part of a replay buffer's storage, as a compact copy, and its writer's state.

    Slicing a ``LazyTensorStorage`` gives a view: saving it would save the whole
    preallocated storage (its capacity). The copy makes the size grow with the
    stored frames only.
    """
    n = len(buffer)
    data = buffer.storage[:n].clone() if n else None
    return {"data": data, "writer": buffer.writer.state_dict()}


def load_buffer_state(buffer: ReplayBuffer, state: Mapping[str, Any]) -> None:
    """Refills ``buffer`` from :func:`buffer_state` (on the buffer's storage device) and restores its writer."""
    data = state["data"]
    if isinstance(data, TensorDictBase) and data.numel():
        buffer.extend(data)
    buffer.writer.load_state_dict(state["writer"])
