"""Torch files that hold only data: saved from plain values, loaded with ``weights_only=True``.

``torch.load`` with the full unpickler (``weights_only`` off) runs whatever a file holds, so a file planted in a
results folder (a shared or downloaded run) would run code when a run resumes from it. Every file
mope reads back (checkpoints, aggregated datasets, the SAC replay buffer) is written here from
tensors and plain containers only, and read with torch's restricted unpickler, which refuses
anything else; a refused or damaged file raises :class:`~mope.errors.CheckpointError` naming it.

A few values of mope's state are not plain (numpy arrays, numpy and torch generators): :func:`encode`
turns them into tagged plain dicts and :func:`decode` rebuilds them. Objects are not saved: a
method's ``state_dict`` gives plain data (OWL's bandit is its :meth:`ExpWeights.state_dict`), so
this module knows no class of the methods it checkpoints.
"""

from __future__ import annotations

import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from mope.errors import CheckpointError
from mope.io import atomic_write

_TAG = "__mope__"


def encode(obj: Any, where: str = "state") -> Any:
    """``obj`` as tensors and plain containers (what ``weights_only=True`` loads).

    Args:
        obj: tensors, numbers, strings, ``None``, lists / tuples / dicts of them, numpy arrays,
            numpy scalars and generators, torch generators.
        where: the value's path, for the error message.

    Raises:
        TypeError: naming the path of a value of any other type (it could not be loaded back safely).
    """
    if obj is None or isinstance(obj, (bool, int, float, str, torch.Tensor, torch.Size)):
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return {_TAG: "ndarray", "data": torch.from_numpy(np.ascontiguousarray(obj)).clone()}
    if isinstance(obj, np.random.Generator):
        return {_TAG: "np_generator", "state": obj.bit_generator.state}
    if isinstance(obj, torch.Generator):
        return {_TAG: "torch_generator", "state": obj.get_state()}
    if isinstance(obj, TensorDictBase):
        return {_TAG: "tensordict", **tensordict_to_plain(obj)}
    if isinstance(obj, tuple):
        return tuple(encode(v, f"{where}[{i}]") for i, v in enumerate(obj))
    if isinstance(obj, list):
        return [encode(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, dict):
        if _TAG in obj:
            raise TypeError(f"{where}: a dict key {_TAG!r} is reserved")
        return {k: encode(v, f"{where}.{k}") for k, v in obj.items()}
    name = type(obj).__name__
    raise TypeError(f"{where}: a {type(obj).__module__}.{name} cannot be saved as plain data; "
                    "keep tensors / numbers / strings / containers in checkpointed state")


def decode(obj: Any) -> Any:
    """Inverse of :func:`encode`."""
    if isinstance(obj, tuple):
        return tuple(decode(v) for v in obj)
    if isinstance(obj, list):
        return [decode(v) for v in obj]
    if not isinstance(obj, dict):
        return obj
    tag = obj.get(_TAG)
    if tag is None:
        return {k: decode(v) for k, v in obj.items()}
    if tag == "ndarray":
        return obj["data"].numpy().copy()
    if tag == "np_generator":
        state = obj["state"]
        gen = np.random.Generator(getattr(np.random, state["bit_generator"])())
        gen.bit_generator.state = state
        return gen
    if tag == "torch_generator":
        gen = torch.Generator()
        gen.set_state(obj["state"])
        return gen
    if tag == "tensordict":
        return tensordict_from_plain(obj)
    raise CheckpointError(f"unknown saved value tag {tag!r}")


def tensordict_to_plain(td: TensorDictBase) -> dict:
    """A TensorDict as ``{"batch_size": [...], "data": {"a.b": tensor}}`` (nested keys joined by dots)."""
    flat = td.flatten_keys(".")
    return {"batch_size": list(td.batch_size),
            "data": {k: flat.get(k).detach().cpu().clone().contiguous() for k in flat.keys()}}


def tensordict_from_plain(obj: dict) -> TensorDict:
    """Inverse of :func:`tensordict_to_plain`."""
    return TensorDict(dict(obj["data"]), batch_size=list(obj["batch_size"])).unflatten_keys(".")


def _refusal(exc: Exception) -> str:
    """What torch's weights-only unpickler refused, in a few words (not its advice on allowing it)."""
    text = str(exc)
    found = re.search(r"GLOBAL ([\w.]+)", text)
    if found:
        return f"it names {found.group(1)}"
    for line in text.splitlines():
        if "Unsupported" in line or "invalid load key" in line:
            return line.replace("WeightsUnpickler error:", "").strip().rstrip(".")
    return _first_line(exc)


def _first_line(exc: Exception) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]


def save(path: str | Path, obj: Any, what: str = "checkpoint") -> Path:
    """Writes ``encode(obj)`` to ``path`` with ``torch.save``, atomically."""
    plain = encode(obj, what)
    return atomic_write(path, lambda tmp: torch.save(plain, tmp))


def load(path: str | Path, what: str = "checkpoint", fix: str = "delete it", mmap: bool = False,
         raw: bool = False) -> Any:
    """Reads a file written by :func:`save` with ``torch.load(weights_only=True)``.

    Args:
        path: the file.
        what: what the file is, for the error message (``"checkpoint"``, ``"dataset"``…).
        fix: what the user should do with a file that cannot be used.
        mmap: memory-map the tensors (large files).
        raw: return the loaded plain value without :func:`decode`.

    Raises:
        CheckpointError: naming the file when it is not there, cannot be read, or holds anything but
            data (it is refused before any of it runs).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{what} {path} does not exist")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as exc:
        if "GLOBAL" in str(exc):  # an object of some class: unpickling it could run code
            raise CheckpointError(f"{what} {path} was refused: it holds more than tensors and plain data, so "
                                  f"opening it could run code ({_refusal(exc)}); nothing in it was run; {fix}") from exc
        raise CheckpointError(f"{what} {path} cannot be read: it is damaged, truncated or not a torch file "
                              f"({_refusal(exc)}); {fix}") from exc
    except (RuntimeError, EOFError, OSError, zipfile.BadZipFile, ValueError, KeyError, AttributeError) as exc:
        raise CheckpointError(f"{what} {path} cannot be read: it is damaged, truncated or not a torch file "
                              f"({_first_line(exc)}); {fix}") from exc
    try:
        return obj if raw else decode(obj)
    except (CheckpointError, KeyError, TypeError, ValueError, AttributeError) as exc:
        raise CheckpointError(f"{what} {path} is not in mope's format ({exc}); {fix}") from exc
