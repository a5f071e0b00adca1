"""One run per workdir: a lock file that names the run holding it.

Two runs writing one phase workdir at once interleave their checkpoints and metrics rows, and
neither notices. `train.train_seeds` and `train.run_seeds` therefore hold `<workdir>/run.lock`
while they run:

    with workdir_lock.hold(["runs/ptr_s0/pretrain"]):   # WorkdirLockedError if another run
      ...                                               # holds it

The lock file is JSON: {"host", "pid", "started" (UTC, ISO 8601), "command"}. It is created
atomically (O_EXCL), so of two runs starting together one wins and the other fails at once,
naming the winner. A lock whose process is gone (same host, no such pid, or a pid reused by a
process that started later) is stale: it is taken over with a log line. A lock of another host
cannot be checked from here, so it is refused with the command that removes it. Holding is
re-entrant within a process (run_seeds holds its workdirs, then train_seeds holds them again).
On several hosts only process 0 locks: every host runs the same command on the same workdir.
"""

from __future__ import annotations

import contextlib
import datetime
import functools
import json
import logging
import os
import socket
import sys
from typing import Callable, Iterable, Iterator

import jax

LOCK_FILE = "run.lock"
_HELD: dict[str, int] = {}  # lock path -> how many nested `hold`s of this process hold it


class WorkdirLockedError(RuntimeError):
  """Another run holds the workdir; the message names it and what to do."""


def lock_path(workdir: str) -> str:
  return os.path.join(os.path.abspath(workdir), LOCK_FILE)


def _process_start(pid: int) -> str | None:
  """When process `pid` started (clock ticks since boot, from /proc), None where unknown: a pid
  that the system reused for a later process has another start time than the lock records."""
  try:
    with open(f"/proc/{pid}/stat", encoding="utf-8") as file:
      return file.read().rsplit(")", 1)[1].split()[19]
  except (OSError, IndexError):
    return None


def _alive(holder: dict) -> bool:
  """Whether the process a lock of this host names still runs."""
  pid = int(holder.get("pid", -1))
  if pid <= 0:
    return False
  try:
    os.kill(pid, 0)
  except ProcessLookupError:
    return False
  except PermissionError:  # another user's process: it exists
    pass
  recorded = holder.get("process_start")
  return recorded is None or _process_start(pid) in (None, recorded)


def _describe(holder: dict) -> str:
  if not holder:  # created this instant, or not a lock of ours
    return "its lock file cannot be read"
  return (f"pid {holder.get('pid')} on host {holder.get('host')}, started "
          f"{holder.get('started')}: {holder.get('command')}")


def _read(path: str) -> dict:
  try:
    with open(path, encoding="utf-8") as file:
      return json.load(file)
  except (OSError, ValueError):  # vanished, or half-written by a run starting right now
    return {}


def _acquire(path: str) -> None:
  me = {"host": socket.gethostname(), "pid": os.getpid(),
        "process_start": _process_start(os.getpid()),
        "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv)}
  os.makedirs(os.path.dirname(path), exist_ok=True)
  for _ in range(3):  # a stale lock is taken over, then the create is tried again
    try:
      descriptor = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
      holder = _read(path)
      if not holder or holder.get("host") != me["host"] or _alive(holder):
        where = "this host" if holder.get("host") == me["host"] else "another host"
        raise WorkdirLockedError(
            f"{os.path.dirname(path)} is in use by another run ({_describe(holder)}). Wait for "
            f"it to end, or use another workdir; if that run no longer runs (on {where}), "
            f"delete the lock: rm {path}") from None
      # Renamed, not deleted: of two runs taking over one stale lock, one renames it and the
      # other finds it gone (and retries), so neither deletes a fresh lock of the other.
      stale = f"{path}.stale.{os.getpid()}"
      try:
        os.rename(path, stale)
      except FileNotFoundError:
        continue
      if _read(stale) != holder:  # another run took it over first: put its lock back
        os.rename(stale, path)
        continue
      os.remove(stale)
      logging.warning("taking over the stale lock of %s: that process no longer runs",
                      _describe(holder))
      continue
    with os.fdopen(descriptor, "w", encoding="utf-8") as file:
      json.dump(me, file)
    return
  raise WorkdirLockedError(f"could not lock {os.path.dirname(path)}: other runs keep taking "
                           f"over {path}")


def _release(path: str) -> None:
  holder = _read(path)
  if holder.get("pid") == os.getpid() and holder.get("host") == socket.gethostname():
    os.remove(path)


@contextlib.contextmanager
def hold(workdirs: Iterable[str]) -> Iterator[None]:
  """Holds the lock of every workdir (all or none) while the block runs."""
  if jax.process_index() != 0:
    yield
    return
  paths = list(dict.fromkeys(lock_path(workdir) for workdir in workdirs))
  acquired = []
  try:
    for path in paths:
      if not _HELD.get(path):
        _acquire(path)
      _HELD[path] = _HELD.get(path, 0) + 1
      acquired.append(path)
    yield
  finally:
    for path in reversed(acquired):
      _HELD[path] -= 1
      if not _HELD[path]:
        del _HELD[path]
        _release(path)


def holding(workdirs_of: Callable[..., Iterable[str]]):
  """A decorator: the function runs holding the locks of `workdirs_of(*args, **kwargs)`."""
  def decorate(function):
    @functools.wraps(function)
    def locked(*args, **kwargs):
      with hold(workdirs_of(*args, **kwargs)):
        return function(*args, **kwargs)
    return locked
  return decorate
