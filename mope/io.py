"""Low-level file output: writing files so that a crash never leaves a half-written one (temporary
sibling, then rename), and JSON that stays valid when a value is NaN or infinite."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Callable


def atomic_write(path: str | Path, write: Callable[[Path], object]) -> Path:
    """Calls ``write(tmp)`` on a temporary sibling of ``path``, then renames it over ``path``.

    The temporary name carries the process id, so concurrent writers (sweep jobs) never share one;
    the last rename wins and readers only ever see a complete file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Writes ``text`` to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def to_json(obj: Any, **kw: Any) -> str:
    """``json.dumps`` with NaN / inf written as ``null``, so the file is always valid JSON.

    Args:
        obj: plain data (dicts, lists, tuples, numbers, strings, ``None``).
        **kw: passed on to :func:`json.dumps` (e.g. ``indent``).

    Returns:
        The JSON text; tuples become lists.
    """
    def clean(x: Any) -> Any:
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    return json.dumps(clean(obj), allow_nan=False, **kw)
