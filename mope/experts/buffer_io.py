"""The SAC expert's replay buffer in a checkpoint, as tensors only.

TorchRL's ``ReplayBuffer.dumps`` / ``loads`` write and read a folder whose ``prefetch.pkl`` (and
``transform.t``) ``loads`` unpickles: a file planted there runs code when a run resumes. mope
writes the buffer as one ``buffer.pt`` of tensors and counters (:func:`save_buffer`) and reads it
with ``weights_only=True`` (:func:`load_buffer`), which refuses anything else.

Checkpoints written before this (TorchRL's folder layout) still resume: :func:`load_buffer` reads
their ``storage/`` memmaps and ``writer/metadata.json`` as raw arrays and JSON, and never opens
``prefetch.pkl`` or ``transform.t``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from mope import safe_io
from mope.errors import CheckpointError

BUFFER_FILE = "buffer.pt"
FORMAT = "mope-replay-buffer-v1"


def save_buffer(rb, folder: str | Path) -> Path:
    """Writes ``rb``'s items, its writer's counters and its generator to ``folder/buffer.pt``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    n = len(rb)
    data = rb.storage.get(torch.arange(n)).flatten_keys(".") if n else None
    state = {"format": FORMAT, "len": n,
             "data": None if data is None else {k: data.get(k).contiguous() for k in data.keys()},
             "writer": rb.writer.state_dict(),
             "rng": buffer_rng_state(rb)}
    return safe_io.save(folder / BUFFER_FILE, state, what=BUFFER_FILE)


def load_buffer(rb, folder: str | Path) -> None:
    """Fills the fresh ``rb`` (same storage size and writer type) from :func:`save_buffer`'s folder.

    Raises:
        CheckpointError: naming the file when it cannot be read, holds code, or is of another format.
    """
    folder = Path(folder)
    fix = f"delete {folder.parent} to start the expert over"
    path = folder / BUFFER_FILE
    if path.is_file():
        state = safe_io.load(path, "replay buffer", fix, mmap=True, raw=True)
        if not isinstance(state, dict) or state.get("format") != FORMAT:
            raise CheckpointError(f"replay buffer {path} is not in format {FORMAT!r}; {fix}")
        n = int(state["len"])
        data = None if state["data"] is None else TensorDict(dict(state["data"]), batch_size=[n]).unflatten_keys(".")
        writer, rng = state["writer"], state["rng"]
    elif (folder / "storage").is_dir():
        n, data, writer, rng = _read_torchrl_layout(folder, fix)
    else:
        raise CheckpointError(f"replay buffer {path} does not exist; {fix}")
    if n > rb.storage.max_size:
        raise CheckpointError(f"replay buffer {folder} holds {n} items, more than expert.buffer_size="
                              f"{rb.storage.max_size}; restore expert.buffer_size or {fix}")
    if n:
        rb.storage.set(torch.arange(n), data)
    rb.writer.load_state_dict(writer)
    if rng is not None and buffer_rng_state(rb) is not None:
        gen = torch.Generator()
        gen.set_state(rng)
        rb.set_rng(gen)


def buffer_rng_state(rb) -> torch.Tensor | None:
    """The state of the buffer's own sampling generator (``None``: it samples from torch's global
    RNG, as mope's SAC buffer does), read through the buffer's public ``state_dict`` (which holds
    references to the storage, not copies)."""
    rng = rb.state_dict().get("_rng")
    return None if rng is None else rng[0]


# ------------------------------------------------------------------- TorchRL's layout, no pickle
def _np_dtype(name: str, where: Path):
    dtype = getattr(torch, name.removeprefix("torch."), None)
    if not isinstance(dtype, torch.dtype):
        raise CheckpointError(f"{where}: unknown dtype {name!r}")
    return dtype, torch.empty(0, dtype=dtype).numpy().dtype


def _read_memmap_dir(folder: Path, rows: int | None, fix: str) -> dict[str, torch.Tensor]:
    """The first ``rows`` rows (``None``: all) of every tensor of a TensorDict memmap folder, read as raw arrays."""
    meta_path = folder / "meta.json"
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"replay buffer {meta_path} cannot be read ({exc}); {fix}") from exc
    out: dict[str, torch.Tensor] = {}
    for key, entry in meta.items():
        if not isinstance(entry, dict):
            continue
        if entry.get("type") == "TensorDict":
            out.update({f"{key}.{k}": v for k, v in _read_memmap_dir(folder / key, rows, fix).items()})
        elif "shape" in entry and "dtype" in entry:
            file = folder / f"{key}.memmap"
            _, np_dtype = _np_dtype(entry["dtype"], file)
            shape = tuple(int(s) for s in entry["shape"])
            if not file.is_file() or file.stat().st_size != math.prod(shape) * np_dtype.itemsize:
                raise CheckpointError(f"replay buffer {file} is missing or truncated; {fix}")
            arr = np.memmap(file, dtype=np_dtype, mode="r", shape=shape)
            out[key] = torch.from_numpy(np.array(arr[:rows]))
        else:
            raise CheckpointError(f"replay buffer {meta_path}: entry {key!r} is not a tensor; {fix}")
    return out


def _read_torchrl_layout(folder: Path, fix: str):
    try:
        n = int(json.loads((folder / "storage" / "storage_metadata.json").read_text())["len"])
        writer = json.loads((folder / "writer" / "metadata.json").read_text())
    except (OSError, ValueError, KeyError) as exc:
        raise CheckpointError(f"replay buffer {folder} (TorchRL layout) cannot be read ({exc}); {fix}") from exc
    flat = _read_memmap_dir(folder / "storage", n, fix) if n else {}
    data = TensorDict(flat, batch_size=[n]).unflatten_keys(".") if n else None
    rng = None
    if (folder / "rng_state").is_dir():
        rng = _read_memmap_dir(folder / "rng_state", None, fix).get("rng_state")
        rng = None if rng is None else rng.to(torch.uint8)
    return n, data, {"_cursor": int(writer["cursor"]), "_write_count": int(writer.get("write_count", n))}, rng
