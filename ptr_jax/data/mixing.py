"""Exact prior/target mixing (paper Sec. 4.2): floor(B * tau) prior rows, the rest target rows.

`MixingSchedule` says how many prior rows batch `step` takes: all of them before
`prior_only_steps` (pre-training), floor(B * tau) from then on (fine-tuning). Pre-training alone
is tau = 1; joint training (COG, BC-joint) is the mixture from step 0 (prior_only_steps = 0); a
fine-tuning run that continues a pre-training run's step counter sets prior_only_steps to where
pre-training stopped. `BatchMixer` draws from two sources, each with `sample(count) -> Batch`,
`get_state()` and `set_state(state)`, and can be checkpointed with its JSON-ready state.
"""

from __future__ import annotations

import dataclasses
import fractions
from typing import Protocol

import numpy as np

from ptr_jax.data.pipeline import concat_batches
from ptr_jax.data.vocab import TaskVocabulary
from ptr_jax.types import Batch


class TransitionSampler(Protocol):
  """What a mixer draws from (InMemorySampler, RldsTransitionSource)."""

  def sample(self, count: int) -> Batch: ...

  def get_state(self) -> dict: ...

  def set_state(self, state: dict) -> None: ...


@dataclasses.dataclass(frozen=True)
class MixingSchedule:
  """tau: prior fraction after `prior_only_steps` steps (paper default 0.9; 0 = target only)."""

  tau: float = 0.9
  prior_only_steps: int = 0

  def __post_init__(self):
    if not 0.0 <= self.tau <= 1.0:
      raise ValueError(f"MixingSchedule: tau must be in [0, 1], got {self.tau}")
    if self.prior_only_steps < 0:
      raise ValueError(f"MixingSchedule: prior_only_steps must be >= 0, got "
                       f"{self.prior_only_steps}")

  @classmethod
  def pretraining(cls) -> "MixingSchedule":
    """Prior data only."""
    return cls(tau=1.0)

  @classmethod
  def finetuning(cls, tau: float = 0.9, start_step: int = 0) -> "MixingSchedule":
    """Prior only before `start_step` (the pre-training steps), tau from then on."""
    return cls(tau=tau, prior_only_steps=start_step)

  @classmethod
  def joint(cls, tau: float = 0.9) -> "MixingSchedule":
    """The mixture from step 0."""
    return cls(tau=tau)

  def tau_at(self, step: int) -> float:
    return 1.0 if step < self.prior_only_steps else self.tau

  def prior_count(self, step: int, batch_size: int) -> int:
    """floor(batch_size * tau_at(step)), computed exactly (0.29 * 100 is 29, not 28)."""
    return int(fractions.Fraction(str(float(self.tau_at(step)))) * batch_size)


class BatchMixer:
  """Batches of `batch_size`: the prior rows first, then the target rows.

  prior / target: samplers; either may be None when the schedule never asks for it (pre-training
  without target data, target-only training).
  """

  def __init__(self, prior: TransitionSampler | None, target: TransitionSampler | None,
               schedule: MixingSchedule, batch_size: int, vocab: TaskVocabulary):
    if batch_size < 1:
      raise ValueError(f"BatchMixer: batch_size must be >= 1, got {batch_size}")
    self.prior, self.target = prior, target
    self.schedule, self.batch_size, self.vocab = schedule, batch_size, vocab
    self.step = 0

  def next(self) -> tuple[Batch, dict[str, float]]:
    """The next batch and its metrics ("data/..." keys, plain Python numbers).

    data/tau (scheduled), data/prior_fraction (realised), data/prior_count, data/target_count,
    and data/task_count/<task> for every task present in the batch.
    """
    parts = [(name, source.sample(count)) for name, source, count in self._draws()]
    for name, part in parts:
      count = self._counts()[name]
      if part.rewards.shape[0] != count:
        raise ValueError(f"BatchMixer: the {name} source returned {part.rewards.shape[0]} rows "
                         f"for {count}")
    batch = concat_batches([part for _, part in parts])
    return batch, self._advance(batch.tasks.argmax(axis=1))

  def next_rows(self) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """The row indices of the next batch in each source's dataset ({"prior": (P,), "target":
    (B - P,)}, an empty role left out) and its metrics, drawn from the same generators as `next`
    would draw that very batch; for sources that hold their dataset (`InMemorySampler`), so that
    the rows can be gathered where a copy of the data lives (on the accelerator)."""
    rows = {name: np.asarray(source.sample_rows(count)) for name, source, count in self._draws()}
    task_ids = [self._source(name).dataset.task_ids[part] for name, part in rows.items()]
    return rows, self._advance(np.concatenate(task_ids) if task_ids else np.zeros(0, np.int64))

  def _counts(self) -> dict[str, int]:
    prior_count = self.schedule.prior_count(self.step, self.batch_size)
    return {"prior": prior_count, "target": self.batch_size - prior_count}

  def _source(self, name: str) -> TransitionSampler | None:
    return self.prior if name == "prior" else self.target

  def _draws(self) -> list[tuple[str, TransitionSampler, int]]:
    """(role, source, rows) of the next batch, prior first; roles with no rows left out."""
    draws = []
    for name, count in self._counts().items():
      if count == 0:
        continue
      source = self._source(name)
      if source is None:
        raise ValueError(f"BatchMixer: step {self.step} needs {count} {name} rows "
                         f"(tau={self.schedule.tau_at(self.step)}) but no {name} source was given")
      draws.append((name, source, count))
    return draws

  def _advance(self, task_ids: np.ndarray) -> dict[str, float]:
    """The metrics of the batch just drawn (task ids of its rows); moves to the next step."""
    counts = self._counts()
    task_counts = np.bincount(task_ids, minlength=self.vocab.size)
    metrics = {
        "data/tau": float(self.schedule.tau_at(self.step)),
        "data/prior_fraction": counts["prior"] / self.batch_size,
        "data/prior_count": counts["prior"],
        "data/target_count": counts["target"],
    }
    metrics.update({f"data/task_count/{self.vocab.names[task_id]}": int(count)
                    for task_id, count in enumerate(task_counts) if count})
    self.step += 1
    return metrics

  def get_state(self) -> dict:
    """JSON-ready: {"step", "prior", "target"} (source states, None for absent sources)."""
    return {"step": self.step,
            "prior": self.prior.get_state() if self.prior is not None else None,
            "target": self.target.get_state() if self.target is not None else None}

  def set_state(self, state: dict) -> None:
    self.step = int(state["step"])
    for name, source in (("prior", self.prior), ("target", self.target)):
      if (source is None) != (state[name] is None):
        checkpoint = "has" if state[name] else "lacks"
        mixer = "lacks" if source is None else "has"
        raise ValueError(f"BatchMixer.set_state: the checkpoint {checkpoint} a {name} source "
                         f"state but this mixer {mixer} one")
      if source is not None:
        source.set_state(state[name])
