"""Orbax and tensorstore errors read for what they mean: one line per error, "the disk is full"
told apart from other failures, and the echoes of a failed orbax operation kept from burying the
error that matters (`checkpoints` wraps every save and restore in `operation`)."""

from __future__ import annotations

import contextlib
import errno
import gc
import logging
import os
import re
import sys
import time
from typing import Callable, Iterator


def summary(error: BaseException) -> str:
  """An orbax or tensorstore error in one line (their messages carry kilobytes of specs)."""
  text = str(error).strip().split("\n")[0].split(" [tensorstore_spec")[0]
  return f"{type(error).__name__}: {text[:300]}"


_NO_SPACE = re.compile(r"No space left on device|Disk quota exceeded|os_error_code='(28|122)'")


def out_of_space(error: BaseException | None) -> bool:
  """Whether `error` or an error it was raised from is ENOSPC (or EDQUOT). Tensorstore reports
  it as a ValueError whose text carries the OS error, so the text is read too."""
  seen = set()
  while error is not None and id(error) not in seen:
    seen.add(id(error))
    if isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT):
      return True
    if _NO_SPACE.search(str(error)):
      return True
    error = error.__cause__ or error.__context__
  return False


_LAST_ABORTED_CALLBACK = [0.0]  # time.monotonic() of the last aborted callback dropped


def _from_orbax(error: BaseException | None) -> bool:
  traceback = getattr(error, "__traceback__", None)
  while traceback is not None:
    if f"{os.sep}orbax{os.sep}" in traceback.tb_frame.f_code.co_filename:
      return True
    traceback = traceback.tb_next
  return False


def _silence_aborted_orbax_work() -> None:
  """Drops the echoes of a failed orbax operation, from the first orbax operation on.

  When one write or read fails, orbax closes its event loop while tensorstore still completes
  the others: each completion prints an "Event loop is closed" traceback through
  sys.unraisablehook, and each of orbax's other write tasks, when garbage-collected (at the
  latest at interpreter shutdown), logs "Task exception was never retrieved" (or
  "_GatheringFuture exception ...") with the same error. For a large state that is hundreds of
  tracebacks after the one error that matters (a full disk on the GPU table ended in 92, the cause
  1,500 lines up). They carry no information the caller's error lacks, and the first ones arrive
  before orbax raises, so the hooks are installed before the first operation and stay (late ones
  arrive until the process exits). Nothing else is dropped: other unraisable errors and log
  records pass on.
  """
  previous = sys.unraisablehook
  if getattr(previous, "drops_aborted_orbax_work", False):
    return

  def hook(unraisable):
    if (isinstance(unraisable.exc_value, RuntimeError)
        and str(unraisable.exc_value) == "Event loop is closed"):
      _LAST_ABORTED_CALLBACK[0] = time.monotonic()
      return
    previous(unraisable)

  def unretrieved_orbax_task(record: logging.LogRecord) -> bool:
    return not ("exception was never retrieved" in record.getMessage()
                and record.exc_info is not None and _from_orbax(record.exc_info[1]))

  hook.drops_aborted_orbax_work = True
  sys.unraisablehook = hook
  logging.getLogger("asyncio").addFilter(unretrieved_orbax_task)


@contextlib.contextmanager
def operation(reported: Callable[[BaseException], bool]) -> Iterator[None]:
  """Holds back orbax's error log records during an orbax operation. If it fails, waits until
  tensorstore's aborted reads and writes have drained (no callback for 0.5 s, at most 10 s), so
  that nothing prints after the caller's error. The records are logged, except for a failure
  that `reported(error)` says the caller reports itself (orbax's threads log it once each)."""
  _silence_aborted_orbax_work()
  held: list[logging.LogRecord] = []

  def hold_errors(record: logging.LogRecord) -> bool:
    if record.levelno >= logging.ERROR:
      held.append(record)
      return False
    return True

  logger = logging.getLogger("absl")  # orbax logs through absl
  logger.addFilter(hold_errors)
  try:
    yield
  except Exception as error:
    _LAST_ABORTED_CALLBACK[0] = deadline = time.monotonic()
    while time.monotonic() < min(deadline + 10.0, _LAST_ABORTED_CALLBACK[0] + 0.5):
      time.sleep(0.05)
    gc.collect()  # orbax's abandoned tasks: their "never retrieved" logs now, not at exit
    if reported(error):
      held.clear()
    raise
  finally:
    logger.removeFilter(hold_errors)
    for record in held:
      logger.handle(record)
