"""How the training loop writes its checkpoints without waiting for them, and stops on SIGTERM.

`Writer` writes one step of every run (one run, or the seeds trained together) in a background
thread, one step at a time, and deletes older checkpoints only once every run's write of that
step succeeded (`checkpoints.prune`): a run killed in between leaves all of its seeds a step in
common, which `resume.align_seed_runs` resumes them from. `run_states` gives the write its own
copy of the state (the next dispatch donates the loop's), a seed-stacked state split per seed,
in one dispatch.

`StopRequest` turns SIGTERM (what `timeout`, SLURM and most schedulers send before they kill) into
a request that the loop reads after its current dispatch: it writes an interim checkpoint at the
step it reached and raises `Terminated`, so re-running the same command loses no training. A
second SIGTERM stops the process at once. `checkpoints.prune` deletes an interim checkpoint once
a regular one after it is written, so checkpoint selection never scores it.

    writer = checkpoint_writer.Writer(asynchronous=True, max_to_keep=2)
    with checkpoint_writer.StopRequest() as stop:
      ...  # after each dispatch, at a checkpoint step or once stop.requested:
      states = checkpoint_writer.run_states(state, 1, vmapped=False, copy=writer.asynchronous)
      writer.submit([dict(workdir=..., step=step, state=states[0], metadata=..., data_state=...)],
                    interim=step % checkpoint_every != 0)  # off the cadence: stopped by SIGTERM
      if stop.requested:
        writer.close()
        raise checkpoint_writer.Terminated(...)
"""

from __future__ import annotations

import concurrent.futures
import functools
import logging
import os
import signal
import threading
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp

from ptr_jax import checkpoints


class Terminated(Exception):
  """The run stopped on SIGTERM after writing an interim checkpoint; the message names it."""


class StopRequest:
  """Within the `with` block, SIGTERM sets `requested` instead of ending the process (in the main
  thread of a single-process run; elsewhere the signal keeps its handler)."""

  def __init__(self):
    self.requested = False
    self._installed = False
    self._previous = None

  def __enter__(self) -> "StopRequest":
    if threading.current_thread() is threading.main_thread() and jax.process_count() == 1:
      self._previous = signal.signal(signal.SIGTERM, self._handle)
      self._installed = True
    return self

  def _handle(self, signum, frame) -> None:
    del frame
    if self.requested:  # the second: stop now
      signal.signal(signum, signal.SIG_DFL)
      os.kill(os.getpid(), signum)
      return
    self.requested = True
    logging.warning("SIGTERM: stopping after the current dispatch, with an interim checkpoint "
                    "(send it again to stop at once)")

  def __exit__(self, *exc_info) -> None:
    if self._installed:  # (None: a handler not set from Python, which cannot be put back)
      signal.signal(signal.SIGTERM,
                    signal.SIG_DFL if self._previous is None else self._previous)
      self._installed = False


@functools.partial(jax.jit, static_argnums=1)
def _split_seeds(tree, num_seeds: int) -> tuple:
  # Slicing leaf by leaf would dispatch one op per leaf and seed in the loop's thread (~1,600
  # for a CQL state of 3 seeds) at every checkpoint.
  return tuple(jax.tree.map(lambda leaf, index=index: leaf[index], tree)
               for index in range(num_seeds))


@jax.jit
def _copy_tree(tree):
  return jax.tree.map(jnp.copy, tree)


def run_states(state, num_runs: int, *, vmapped: bool, copy: bool) -> tuple:
  """One state per run: the seeds of a seed-stacked `state` (vmapped; new arrays), else `state`
  itself, copied when `copy` (what a background write needs, since the next dispatch donates
  the loop's state)."""
  if vmapped:
    return _split_seeds(state, num_runs)
  return (_copy_tree(state) if copy else state,)


def _write(saves: Sequence[Mapping], interim: bool, max_to_keep: int | None) -> None:
  for kwargs in saves:
    checkpoints.save(**kwargs, interim=interim)
  for kwargs in saves:
    checkpoints.prune(kwargs["workdir"], max_to_keep)


class Writer:
  """Checkpoint writes of one step of every run at a time, in one background thread when
  `asynchronous` (a single host; several hosts write in the loop, as orbax coordinates them). A
  failed write raises at the next `submit` or `wait`."""

  def __init__(self, *, asynchronous: bool, max_to_keep: int | None):
    self.asynchronous = asynchronous
    self._max_to_keep = max_to_keep
    self._executor = concurrent.futures.ThreadPoolExecutor(1) if asynchronous else None
    self._pending: concurrent.futures.Future | None = None

  def submit(self, saves: Sequence[Mapping], *, interim: bool = False) -> None:
    """Writes `saves` (the keyword arguments of `checkpoints.save`, one dict per run, all of one
    step), then prunes each run's older checkpoints; the previous write is awaited first."""
    self.wait()
    if self._executor is None:
      _write(saves, interim, self._max_to_keep)
    else:
      self._pending = self._executor.submit(_write, saves, interim, self._max_to_keep)

  def wait(self, reraise: bool = True) -> None:
    pending, self._pending = self._pending, None
    if pending is None:
      return
    try:
      pending.result()
    except Exception:  # pylint: disable=broad-except
      if reraise:
        raise
      logging.exception("a checkpoint write failed while the run was stopping")

  def close(self, reraise: bool = True) -> None:
    """Waits for the last write, then ends the thread."""
    try:
      self.wait(reraise)
    finally:
      if self._executor is not None:
        self._executor.shutdown()
