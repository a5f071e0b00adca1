"""The task vocabulary: task name -> one-hot id, with reserved slots and aliases.

PTR conditions the policy and the critics on a one-hot task id. Pre-training fixes the size of
the one-hot, so new target tasks get an id in one of two ways (paper Sec. 4.2):
  - a placeholder slot reserved at pre-training time, never trained until fine-tuning, and bound
    to the target task with `bind_placeholder`;
  - an alias that re-targets an existing id
    (`with_alias("put cup in new bowl", "put cup in bowl")`).
The vocabulary is saved with every checkpoint (`to_dict` / `from_dict`), and a restore refuses a
vocabulary whose trained ids moved (`check_compatible`).
"""

from __future__ import annotations

import dataclasses
from typing import Iterable, Mapping

import numpy as np

PLACEHOLDER_PREFIX = "<placeholder_"


def placeholder_name(slot: int) -> str:
  return f"{PLACEHOLDER_PREFIX}{slot}>"


@dataclasses.dataclass(frozen=True)
class TaskVocabulary:
  """Ids 0..len(names)-1, one per name; aliases map extra names onto existing ids.

  names: every slot in id order: the pre-training tasks, then the reserved slots (named
    "<placeholder_i>" until bound to a target task).
  aliases: extra task name -> the name whose id it reuses.
  """

  names: tuple[str, ...]
  aliases: Mapping[str, str] = dataclasses.field(default_factory=dict)

  def __post_init__(self):
    object.__setattr__(self, "names", tuple(self.names))
    object.__setattr__(self, "aliases", dict(sorted(dict(self.aliases).items())))
    if not self.names:
      raise ValueError("TaskVocabulary: needs at least one task")
    duplicates = sorted({name for name in self.names if self.names.count(name) > 1})
    if duplicates:
      raise ValueError(f"TaskVocabulary: duplicate task names {duplicates}")
    for alias, target in self.aliases.items():
      if alias in self.names:
        raise ValueError(f"TaskVocabulary: alias {alias!r} is already a task name")
      if target not in self.names:
        raise ValueError(f"TaskVocabulary: alias {alias!r} points to unknown task {target!r}")

  @classmethod
  def build(cls, tasks: Iterable[str], *, num_placeholders: int = 0,
            aliases: Mapping[str, str] | None = None) -> "TaskVocabulary":
    """Sorted unique `tasks` get ids 0..k-1, then `num_placeholders` reserved slots."""
    if num_placeholders < 0:
      raise ValueError(f"TaskVocabulary.build: num_placeholders must be >= 0, got "
                       f"{num_placeholders}")
    names = sorted(set(tasks)) + [placeholder_name(slot) for slot in range(num_placeholders)]
    return cls(tuple(names), aliases or {})

  @property
  def size(self) -> int:
    """Length N of the one-hot."""
    return len(self.names)

  @property
  def free_placeholders(self) -> tuple[str, ...]:
    """Reserved slots not yet bound to a target task, in id order."""
    return tuple(name for name in self.names if name.startswith(PLACEHOLDER_PREFIX))

  def __contains__(self, task: str) -> bool:
    return task in self.names or task in self.aliases

  def id(self, task: str) -> int:
    """The one-hot index of a task or alias; ValueError naming the options for unknown tasks."""
    task = self.aliases.get(task, task)
    try:
      return self.names.index(task)
    except ValueError:
      raise ValueError(
          f"unknown task {task!r}; the vocabulary has {self.size} slots: {list(self.names)}"
          f"{' and aliases ' + str(sorted(self.aliases)) if self.aliases else ''}. Bind a new "
          "target task to a reserved slot (bind_placeholder) or alias it to an existing task "
          "(with_alias)") from None

  def ids(self, tasks: Iterable[str]) -> np.ndarray:
    """(len(tasks),) int32 ids."""
    return np.asarray([self.id(task) for task in tasks], np.int32)

  def one_hot(self, task_ids: np.ndarray) -> np.ndarray:
    """(B,) integer ids -> (B, N) float32 one-hot."""
    task_ids = np.asarray(task_ids)
    if task_ids.size and (task_ids.min() < 0 or task_ids.max() >= self.size):
      raise ValueError(f"one_hot: task ids must lie in [0, {self.size}), got "
                       f"[{task_ids.min()}, {task_ids.max()}]")
    return np.eye(self.size, dtype=np.float32)[task_ids]

  def bind_placeholder(self, task: str, slot: str | None = None) -> "TaskVocabulary":
    """A copy in which reserved slot `slot` (default: the first free one) is named `task`."""
    if task in self:
      raise ValueError(f"bind_placeholder: task {task!r} already has id {self.id(task)}")
    free = self.free_placeholders
    if not free:
      raise ValueError(f"bind_placeholder: no free reserved slot for {task!r}; pre-train with "
                       "num_placeholders > 0 or alias the task to an existing one (with_alias)")
    slot = free[0] if slot is None else slot
    if slot not in free:
      raise ValueError(f"bind_placeholder: {slot!r} is not a free reserved slot; free: "
                       f"{list(free)}")
    names = tuple(task if name == slot else name for name in self.names)
    return TaskVocabulary(names, self.aliases)

  def with_alias(self, alias: str, existing_task: str) -> "TaskVocabulary":
    """A copy in which `alias` re-targets the id of `existing_task`."""
    if alias in self:
      raise ValueError(f"with_alias: task {alias!r} already has id {self.id(alias)}")
    target = self.names[self.id(existing_task)]
    return TaskVocabulary(self.names, {**self.aliases, alias: target})

  def check_compatible(self, restored: "TaskVocabulary") -> None:
    """Raise ValueError unless `self` extends `restored` (same slots; only placeholders bound)."""
    if self.size != restored.size:
      raise ValueError(f"task vocabulary mismatch: {self.size} slots here, {restored.size} in the "
                       "checkpoint; the one-hot size is fixed at pre-training time")
    for slot, (mine, theirs) in enumerate(zip(self.names, restored.names)):
      if mine != theirs and not theirs.startswith(PLACEHOLDER_PREFIX):
        raise ValueError(f"task vocabulary mismatch at id {slot}: {mine!r} here, {theirs!r} in "
                         "the checkpoint")

  def to_dict(self) -> dict:
    """JSON-ready {"names": [...], "aliases": {...}}."""
    return {"names": list(self.names), "aliases": dict(self.aliases)}

  @classmethod
  def from_dict(cls, data: Mapping) -> "TaskVocabulary":
    if set(data) != {"names", "aliases"}:
      raise ValueError(f"TaskVocabulary.from_dict: expected keys ['aliases', 'names'], got "
                       f"{sorted(data)}")
    return cls(tuple(data["names"]), dict(data["aliases"]))
