"""Each host of a multi-host run reads only its share of the data, and a checkpoint keeps every
host's data-stream position.

    records = host_shares.host_share(records, [record.length for record in records])
    dataset = host_shares.process_share(dataset)       # this host's whole episodes
    mixer = host_shares.host_mixer(prior, target, schedule, global_batch_size, vocab)

Episodes are split whole (s' never crosses hosts) and balanced by steps, deterministically, so
every host computes the same split; over all hosts each global batch holds exactly floor(B * tau)
prior rows. A checkpoint holds every host's sampler positions (`checkpoint_data_state`,
`host_data_state`), so a run resumed on as many hosts draws what the interrupted one would have.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from typing import Sequence, TypeVar

import jax
import numpy as np

from ptr_jax.data.memory import InMemoryDataset
from ptr_jax.data.mixing import BatchMixer, MixingSchedule, TransitionSampler
from ptr_jax.data.vocab import TaskVocabulary

Item = TypeVar("Item")


def split_balanced(lengths: Sequence[int], parts: int) -> list[list[int]]:
  """Positions 0..len(lengths)-1 in `parts` groups of nearly equal total length.

  Longest first onto the lightest group (ties: the lower group); every group is sorted and
  non-empty, and the result is deterministic, so every host computes the same split.
  """
  if parts < 1:
    raise ValueError(f"split_balanced: parts must be >= 1, got {parts}")
  if len(lengths) < parts:
    raise ValueError(f"split_balanced: {len(lengths)} item(s) cannot fill {parts} parts; every "
                     "host and device needs at least one whole episode")
  groups, totals = [[] for _ in range(parts)], [0] * parts
  for position in sorted(range(len(lengths)), key=lambda p: (-lengths[p], p)):
    lightest = min(range(parts), key=lambda g: (totals[g], g))
    groups[lightest].append(position)
    totals[lightest] += lengths[position]
  return [sorted(group) for group in groups]


def _process(process_index: int | None, process_count: int | None) -> tuple[int, int]:
  index = jax.process_index() if process_index is None else process_index
  count = jax.process_count() if process_count is None else process_count
  if not 0 <= index < count:
    raise ValueError(f"process_index {index} is not in [0, {count})")
  return index, count


def host_share(items: Sequence[Item], lengths: Sequence[int], *, process_index: int | None = None,
               process_count: int | None = None) -> list[Item]:
  """This host's items (e.g. RLDS `EpisodeRecord`s before any frame is decoded, with lengths
  [record.length ...]), balanced by length over hosts; defaults: this process of all processes.

  Feed the share to `RldsTransitionSource(index, records, ...)` or
  `InMemoryDataset.from_episodes`, so that each host reads and decodes only its own episodes.
  """
  if len(items) != len(lengths):
    raise ValueError(f"host_share: {len(items)} items but {len(lengths)} lengths")
  index, count = _process(process_index, process_count)
  return [items[p] for p in split_balanced(lengths, count)[index]]


def episode_lengths(dataset: InMemoryDataset) -> list[int]:
  return np.diff(dataset.episode_starts).tolist()


def process_share(dataset: InMemoryDataset, *, process_index: int | None = None,
                  process_count: int | None = None) -> InMemoryDataset:
  """This host's whole episodes of an InMemoryDataset (s' never crosses hosts), balanced by steps.

  For data every host can read cheaply; to avoid reading the others' episodes at all, split the
  episode records with `host_share` before loading.
  """
  index, count = _process(process_index, process_count)
  return dataset.episodes_subset(split_balanced(episode_lengths(dataset), count)[index])


def share_of(total: int, index: int, count: int) -> int:
  """Part `index` of `total` split into `count` near-equal integers (the first total % count get
  one more); the parts sum to `total` exactly."""
  return total // count + (1 if index < total % count else 0)


@dataclasses.dataclass(frozen=True)
class HostShareSchedule:
  """A MixingSchedule seen from one host: the host's part of floor(B * tau) for the GLOBAL batch.

  Per-host floor(B/P * tau) would lose rows (B=64, P=4, tau=0.9: 4 * 14 = 56 instead of 57); here
  the hosts' prior counts add up to exactly schedule.prior_count(step, global_batch_size).
  """

  schedule: MixingSchedule
  global_batch_size: int
  process_index: int
  process_count: int

  def __post_init__(self):
    if self.global_batch_size % self.process_count:
      raise ValueError(f"HostShareSchedule: global batch {self.global_batch_size} is not divisible "
                       f"by {self.process_count} processes")

  @property
  def local_batch_size(self) -> int:
    return self.global_batch_size // self.process_count

  def tau_at(self, step: int) -> float:
    return self.schedule.tau_at(step)

  def prior_count(self, step: int, batch_size: int) -> int:
    if batch_size != self.local_batch_size:
      raise ValueError(f"HostShareSchedule: asked for a batch of {batch_size}, but this host's "
                       f"share is {self.local_batch_size} rows")
    total = self.schedule.prior_count(step, self.global_batch_size)
    return share_of(total, self.process_index, self.process_count)


def host_mixer(prior: TransitionSampler | None, target: TransitionSampler | None,
               schedule: MixingSchedule, global_batch_size: int, vocab: TaskVocabulary, *,
               process_index: int | None = None, process_count: int | None = None) -> BatchMixer:
  """A BatchMixer for this host's share (global_batch_size / process_count rows) of each batch.

  prior / target sample from this host's data (`process_share`; seed each host differently when
  hosts share data). Over all hosts each global batch holds exactly floor(B * tau) prior rows
  (`HostShareSchedule`); its data/... metrics describe this host's share.
  """
  index, count = _process(process_index, process_count)
  share = HostShareSchedule(schedule, global_batch_size, index, count)
  return BatchMixer(prior, target, share, share.local_batch_size, vocab)


# ---------------------------------------------------------------------------------------------
# The hosts' data-stream positions in a checkpoint.


def checkpoint_data_state(state: dict) -> dict:
  """What a checkpoint stores of the data streams: this host's `state` (`BatchMixer.get_state()`)
  on one host; on several, {"hosts": [every host's state, in process order]}, gathered by a
  collective, so every host must call it at the same save (the train loop does) and the one
  checkpoint holds every host's sampler positions."""
  if jax.process_count() == 1:
    return state
  from jax.experimental import multihost_utils  # pylint: disable=import-outside-toplevel
  encoded = np.frombuffer(json.dumps(state).encode(), np.uint8)
  length = int(np.max(multihost_utils.process_allgather(np.int64(encoded.size))))
  rows = multihost_utils.process_allgather(np.pad(encoded, (0, length - encoded.size)))
  return {"hosts": [json.loads(bytes(row).rstrip(b"\0")) for row in np.asarray(rows)]}


def host_data_state(saved: dict, *, process_index: int | None = None,
                    process_count: int | None = None) -> dict | None:
  """This host's part of a `checkpoint_data_state` record, or None (logged) when the checkpoint
  was written by another number of hosts: the hosts' episode shares differ then, so each host's
  data stream starts afresh. Defaults: this process of all processes."""
  index, count = _process(process_index, process_count)
  hosts = saved["hosts"] if "hosts" in saved else [saved]
  if len(hosts) != count:
    logging.warning("the checkpoint's data streams were written by %d host(s), this run has %d: "
                    "each host's data stream restarts (the state resumes exactly)", len(hosts),
                    count)
    return None
  return hosts[index]
