"""One run per output folder: a lock file created with ``O_EXCL``, holding its owner's pid and host.

Two runs writing one folder (say two seeds given the same ``continual.out_dir``) would interleave
their checkpoints and leave a ``results.json`` of only one of them. :class:`FolderLock` makes the
second one stop at start-up with a message naming the folder and the owner. A lock whose owner is
gone (a killed run: its pid is dead on this host, or the pid now belongs to a younger process) is
stale and taken over; a lock from another host is never guessed stale (the message says how to
remove it).
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

from mope.errors import LockError

LOCK_NAME = ".mope.lock"


def _start_time(pid: int) -> str | None:
    """The process's start time in clock ticks since boot (Linux ``/proc``; ``None`` elsewhere)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _owner_text(owner: dict) -> str:
    return f"pid {owner.get('pid')} on {owner.get('host')}, started {owner.get('started', '?')}"


class FolderLock:
    """``with FolderLock(folder):`` holds ``folder/.mope.lock`` for the block.

    Args:
        folder: the output folder (created if missing).
        what: the config key that names the folder, for the message (e.g. ``continual.out_dir``).

    Raises:
        LockError: when a live run owns the folder.
    """

    def __init__(self, folder: str | Path, what: str = "output folder"):
        self.folder, self.what = Path(folder), what
        self.path = self.folder / LOCK_NAME
        self.owner = {"pid": os.getpid(), "host": socket.gethostname(), "proc_start": _start_time(os.getpid()),
                      "started": time.strftime("%Y-%m-%d %H:%M:%S")}
        self._held = False

    def _read(self, path: Path | None = None) -> dict | None:
        try:
            return json.loads((path or self.path).read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError):
            return {}  # unreadable (a writer killed between create and write): treated as stale below

    def _stale(self, owner: dict) -> bool:
        if not owner:
            # Unreadable: stale unless it is brand new (its writer may still be writing it).
            try:
                return time.time() - self.path.stat().st_mtime > 10
            except FileNotFoundError:
                return True
        if owner.get("host") != self.owner["host"]:
            return False
        pid = int(owner.get("pid", -1))
        if pid <= 0 or not _alive(pid):
            return True
        started = owner.get("proc_start")
        return started is not None and _start_time(pid) not in (None, started)  # the pid was reused

    def _create(self) -> bool:
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as f:
            json.dump(self.owner, f)
        return True

    def acquire(self) -> "FolderLock":
        self.folder.mkdir(parents=True, exist_ok=True)
        for _ in range(3):
            if self._create():
                self._held = True
                return self
            owner = self._read()
            if owner is None:
                continue  # released in between: try again
            if owner and owner.get("pid") == self.owner["pid"] and owner.get("host") == self.owner["host"]:
                raise LockError(f"{self.what} {self.folder} is already in use by this process (pid {owner['pid']}); "
                                "give each run its own folder")
            if not self._stale(owner):
                hint = ("wait for it to finish, stop it, or give this run another folder"
                        if owner.get("host") == self.owner["host"] else
                        f"if that run is gone, delete {self.path}; else give this run another folder")
                raise LockError(f"{self.what} {self.folder} is in use by another run ({_owner_text(owner)}); {hint}")
            # Stale: replace it by rename so that of two runs taking it over only one succeeds.
            grave = self.path.with_name(f"{LOCK_NAME}.stale-{os.getpid()}")
            try:
                os.replace(self.path, grave)
            except FileNotFoundError:
                continue
            taken = self._read(grave) or {}
            grave.unlink(missing_ok=True)
            if taken and taken != owner:  # we moved a lock someone else had just created: put it back
                self._restore(taken)
                continue
            print(f"taking over the stale lock of {self.folder} ({_owner_text(owner) if owner else 'unreadable'})")
        raise LockError(f"{self.what} {self.folder}: could not take its lock {self.path}; "
                        "another run keeps taking it; try again")

    def _restore(self, owner: dict) -> None:
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return
        with os.fdopen(fd, "w") as f:
            json.dump(owner, f)

    def release(self) -> None:
        """Removes the lock file if this object still owns it."""
        if not self._held:
            return
        self._held = False
        owner = self._read()
        if owner and owner.get("pid") == self.owner["pid"] and owner.get("host") == self.owner["host"]:
            self.path.unlink(missing_ok=True)

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
