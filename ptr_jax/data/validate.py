"""Dataset checks with readable problems, shared by `launch.validate_data` and the trainer.

`check_episode` inspects one episode's numeric step arrays (numpy only, so it also checks
simulator episodes in memory). `ptr_jax.data.index.load_index` runs it on every episode while it
builds the metadata index, compares the stored features with the bridge layout, turns read
errors of damaged files into problems naming the file, and keeps the resulting
`ValidationReport` in the index cache, so the trainer repeats the CLI's checks for free and
refuses bad data with the same message (`DataValidationError`).

A problem is something training must not read: a missing or mistyped feature, a damaged file,
a non-finite value, an empty or one-step episode, misplaced is_first / is_last flags. Action
magnitudes are not problems but statistics (`statistics.ActionStatistics`: real robots record
actions beyond any nominal bound, and normalisation clips them), and a truncated episode (no
is_last at all) is counted in one summary line.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from ptr_jax.data.episode import ACTION_DIMS, STATE_DIMS
from ptr_jax.data.statistics import ActionStatistics


class DataValidationError(ValueError):
  """Raised when a dataset fails validation; the message lists every problem."""


def check_episode(where: str, steps: dict[str, np.ndarray]) -> list[str]:
  """Problems of one episode, each prefixed with `where` (its file_path and id) and a step index.

  steps: "action" (T, 7), "state" (T, 7), "reward" (T,), "discount" (T,), "is_first" (T,) bool,
    "is_last" (T,) bool and optionally "language_embedding_finite" (T,) bool.
  Reports empty and one-step episodes, actions or states of another shape or of a non-float
  dtype, non-finite values, an is_first not exactly at the first step, and an is_last anywhere
  but the last step (no is_last at all is a truncated episode, not a problem).
  """
  length = len(steps["action"])
  if length == 0:
    return [f"{where}: empty episode (0 steps)"]
  problems = []
  if length == 1:
    problems.append(f"{where}: one-step episode (a transition needs two observations)")
  malformed = []
  for key, dims in (("action", ACTION_DIMS), ("state", STATE_DIMS)):
    values = np.asarray(steps[key])
    if values.shape != (length, dims):
      malformed.append(f"{where}: {key} has shape {values.shape}, expected ({length}, {dims})")
    elif not np.issubdtype(values.dtype, np.floating):
      malformed.append(f"{where}: {key} has dtype {values.dtype}, expected float32")
  if malformed:
    return problems + malformed  # the checks below need well-formed arrays
  for key in ("action", "state", "reward", "discount"):
    values = np.asarray(steps[key], np.float64).reshape(length, -1)
    bad_steps = np.flatnonzero(~np.isfinite(values).all(axis=1))
    if bad_steps.size:
      problems.append(f"{where} step {bad_steps[0]}: non-finite {key} "
                      f"({bad_steps.size} of {length} steps)")
  if "language_embedding_finite" in steps:
    bad_steps = np.flatnonzero(~np.asarray(steps["language_embedding_finite"]))
    if bad_steps.size:
      problems.append(f"{where} step {bad_steps[0]}: non-finite language_embedding "
                      f"({bad_steps.size} of {length} steps)")
  first = np.asarray(steps["is_first"], bool)
  wrong = np.flatnonzero(first != (np.arange(length) == 0))
  if wrong.size:
    problems.append(f"{where} step {wrong[0]}: is_first must be set exactly at step 0")
  last = np.asarray(steps["is_last"], bool)
  early = np.flatnonzero(last[:-1])
  if early.size:
    problems.append(f"{where} step {early[0]}: is_last must be set only at the last step "
                    f"{length - 1} (or at no step, for a truncated episode)")
  return problems


def is_truncated(is_last: np.ndarray) -> bool:
  """An episode is truncated when no step has is_last: the recording stops before its end."""
  return not np.asarray(is_last, bool).any()


@dataclasses.dataclass
class ValidationReport:
  """What `launch.validate_data` prints; `to_json` has the keys the CLI's --json promises.

  layouts: episodes per file_path layout ("v1", "v2"; `metadata.LAYOUTS`).
  scene_counts / task_counts: name -> [episodes, steps].
  truncated: episodes with no is_last step; truncated_example: the key of the first.
  action_statistics: `ActionStatistics.to_json()`, None when no action could be read.
  """

  dataset: str
  episodes: int
  steps: int
  layouts: dict[str, int]
  scenes: list[str]
  tasks: list[str]
  scene_counts: dict[str, list[int]]
  task_counts: dict[str, list[int]]
  cameras: list[str]
  truncated: int
  truncated_example: str
  action_statistics: dict | None
  state_min: list[float]
  state_max: list[float]
  problems: list[str]

  @classmethod
  def failed(cls, dataset: str, problems: list[str], episodes: int = 0) -> "ValidationReport":
    """The report of a dataset that could not be read at all (its layout or its file)."""
    return cls(dataset=dataset, episodes=episodes, steps=0, layouts={}, scenes=[], tasks=[],
               scene_counts={}, task_counts={}, cameras=[], truncated=0, truncated_example="",
               action_statistics=None, state_min=[], state_max=[], problems=list(problems))

  @property
  def ok(self) -> bool:
    return not self.problems

  @property
  def statistics(self) -> ActionStatistics | None:
    if self.action_statistics is None:
      return None
    return ActionStatistics.from_json(self.action_statistics)

  def to_json(self) -> dict:
    return dataclasses.asdict(self)

  @classmethod
  def from_json(cls, data: dict) -> "ValidationReport":
    return cls(**data)

  def format_problems(self) -> str:
    lines = [f"dataset {self.dataset} failed validation with {len(self.problems)} problem(s):"]
    lines += [f"  - {problem}" for problem in self.problems]
    return "\n".join(lines)

  def truncation_line(self) -> str:
    """The one-line summary of truncated episodes (what training does with them)."""
    if not self.truncated:
      return "truncated episodes: none"
    return (f"truncated episodes: {self.truncated} of {self.episodes} have no is_last step (e.g. "
            f"{self.truncated_example}): their last steps get no reward and are not terminal; "
            "leave them out with drop_truncated=True in the episode filter "
            "(data.prior_filter / data.target_filter)")

  def format_text(self) -> str:
    def numbers(values):
      return "[" + ", ".join(f"{value:.4g}" for value in values) + "]"
    layouts = ", ".join(f"{name} {count}" for name, count in sorted(self.layouts.items()))
    lines = [
        f"dataset: {self.dataset}",
        f"episodes: {self.episodes}" + (f" (file_path layouts: {layouts})" if layouts else ""),
        f"steps: {self.steps}",
    ]
    if self.steps:  # else nothing could be read (the layout or the file is wrong)
      lines += [f"cameras with real images: {', '.join(self.cameras) or 'none'}",
                *count_table("scenes", self.scene_counts),
                *count_table("tasks", {json.dumps(task): counts
                                       for task, counts in self.task_counts.items()}),
                self.truncation_line()]
    statistics = self.statistics
    if statistics is not None:
      lines += statistics.format_text()
    if self.state_min:
      lines.append(f"state range: min {numbers(self.state_min)} max {numbers(self.state_max)}")
    lines.append(self.format_problems() if self.problems else "problems: none")
    return "\n".join(lines)


def count_table(title: str, counts: dict[str, list[int]]) -> list[str]:
  """"<title> (n):" and one "name  episodes  steps" row per entry, names aligned."""
  width = max([len(name) for name in counts] + [len(title) + 5])
  lines = [f"{title} ({len(counts)}):".ljust(width + 2) + f"{'episodes':>10}{'steps':>10}"]
  lines += [f"  {name.ljust(width)}{episodes:>10}{steps:>10}"
            for name, (episodes, steps) in sorted(counts.items())]
  return lines


def require_valid(report: ValidationReport) -> None:
  """Raise DataValidationError (with every problem listed) unless the report is clean."""
  if not report.ok:
    raise DataValidationError(report.format_problems())
