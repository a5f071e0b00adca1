"""Dataset checks with readable problems, shared by `launch.validate_data` and the trainer.

`check_episode` inspects one episode's numeric step arrays (numpy only, so it also checks
simulator episodes in memory). `ptr_jax.data.index.load_index` runs it on every episode while it
builds the metadata index, compares the stored features with the bridge layout, and keeps the
resulting `ValidationReport` in the index cache, so the trainer repeats the CLI's checks for free
and refuses bad data with the same message (`DataValidationError`).
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from ptr_jax.types import ActionBounds

# Raw actions may exceed the bounds by this much (float rounding in converted data) unflagged.
ACTION_BOUND_TOLERANCE = 1e-5


class DataValidationError(ValueError):
  """Raised when a dataset fails validation; the message lists every problem."""


def check_episode(where: str, steps: dict[str, np.ndarray], action_bounds: ActionBounds,
                  ) -> list[str]:
  """Problems of one episode, each prefixed with `where` (its file_path and id) and a step index.

  steps: "action" (T, A), "state" (T, 7), "reward" (T,), "discount" (T,), "is_first" (T,) bool,
    "is_last" (T,) bool and optionally "language_embedding_finite" (T,) bool.
  Reports empty and one-step episodes, non-finite values, actions outside `action_bounds`, and
  is_first/is_last flags that are not exactly at the first/last step.
  """
  actions = np.asarray(steps["action"])
  length = actions.shape[0]
  if length == 0:
    return [f"{where}: empty episode (0 steps)"]
  problems = []
  if length == 1:
    problems.append(f"{where}: one-step episode (a transition needs two observations)")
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
  low = np.asarray(action_bounds.low) - ACTION_BOUND_TOLERANCE
  high = np.asarray(action_bounds.high) + ACTION_BOUND_TOLERANCE
  with np.errstate(invalid="ignore"):
    outside = (actions < low) | (actions > high)
  for dim in np.flatnonzero(outside.any(axis=0)):
    bad_steps = np.flatnonzero(outside[:, dim])
    problems.append(
        f"{where} step {bad_steps[0]}: action[{dim}] = {actions[bad_steps[0], dim]:.6g} outside "
        f"[{action_bounds.low[dim]}, {action_bounds.high[dim]}] ({bad_steps.size} of {length} steps)")
  expected_first = np.arange(length) == 0
  expected_last = np.arange(length) == length - 1
  for key, expected in (("is_first", expected_first), ("is_last", expected_last)):
    wrong = np.flatnonzero(np.asarray(steps[key], bool) != expected)
    if wrong.size:
      problems.append(f"{where} step {wrong[0]}: {key} must be set exactly at step "
                      f"{0 if key == 'is_first' else length - 1}")
  return problems


@dataclasses.dataclass
class ValidationReport:
  """What `launch.validate_data` prints; `to_json` has the keys the CLI's --json promises."""

  dataset: str
  episodes: int
  steps: int
  scenes: list[str]
  tasks: list[str]
  cameras: list[str]
  action_min: list[float]
  action_max: list[float]
  state_min: list[float]
  state_max: list[float]
  problems: list[str]

  @property
  def ok(self) -> bool:
    return not self.problems

  def to_json(self) -> dict:
    return dataclasses.asdict(self)

  @classmethod
  def from_json(cls, data: dict) -> "ValidationReport":
    return cls(**data)

  def format_problems(self) -> str:
    lines = [f"dataset {self.dataset} failed validation with {len(self.problems)} problem(s):"]
    lines += [f"  - {problem}" for problem in self.problems]
    return "\n".join(lines)

  def format_text(self) -> str:
    def numbers(values):
      return "[" + ", ".join(f"{value:.4g}" for value in values) + "]"
    lines = [
        f"dataset: {self.dataset}",
        f"episodes: {self.episodes}",
        f"steps: {self.steps}",
        f"scenes ({len(self.scenes)}): {', '.join(self.scenes)}",
        f"tasks ({len(self.tasks)}): {', '.join(json.dumps(task) for task in self.tasks)}",
        f"cameras with real images: {', '.join(self.cameras) or 'none'}",
        f"action range: min {numbers(self.action_min)} max {numbers(self.action_max)}",
        f"state range: min {numbers(self.state_min)} max {numbers(self.state_max)}",
    ]
    lines.append(self.format_problems() if self.problems else "problems: none")
    return "\n".join(lines)


def require_valid(report: ValidationReport) -> None:
  """Raise DataValidationError (with every problem listed) unless the report is clean."""
  if not report.ok:
    raise DataValidationError(report.format_problems())
