"""What an experiment's data config selects, and its refusals, decided before any training step.

An RLDS experiment's `data` config names up to three sets of episodes:
  prior    data.prior_path with data.prior_filter
  target   data.target_path with data.target_filter, less the held-out episodes
  heldout  data.heldout_path with data.target_filter, else data.heldout_fraction of the target
           episodes (`split_by_episode` with data.split_seed, as `InMemoryDataset.split` does)
`make_plan` resolves each from the metadata index (no frame is decoded) and lists what would go
wrong: a filter that selects no episode (named with the dataset's scenes and tasks), or target
or held-out episodes that are also prior episodes, or held-out episodes that are also target
ones (by episode identity, "file_path#episode_id"). `check` raises those problems;
`training_data.load_datasets` calls it, and `launch.inspect_data` prints the plan so a user sees before
training what each role holds (that the held-out kitchen is really held out).

`action_bounds` gives the bounds that map actions to [-1, 1], as data.action_normalization
chooses (`statistics` explains "dataset" and "fixed"); the checkpoints store them.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from ptr_jax.data import index as index_lib
from ptr_jax.data import layout as layout_lib
from ptr_jax.data import validate
from ptr_jax.data.filters import EpisodeFilter, select_episodes, split_by_episode
from ptr_jax.data.index import DatasetIndex, EpisodeRecord
from ptr_jax.data.statistics import NORMALIZATIONS
from ptr_jax.types import ActionBounds


class DataPlanError(ValueError):
  """A data config whose selection cannot train; the message lists every problem."""


@dataclasses.dataclass(frozen=True)
class RoleSelection:
  """The episodes one role takes: from `path` ("<data_dir>/<name>"), chosen as `source` says."""

  role: str
  path: str
  source: str
  index: DatasetIndex
  records: tuple[EpisodeRecord, ...]

  def format_text(self) -> list[str]:
    report = self.index.report
    steps = sum(record.length for record in self.records)
    truncated = sum(record.truncated for record in self.records)
    scenes: dict[str, list[int]] = {}
    tasks: dict[str, list[int]] = {}
    for record in self.records:
      for counts, name in ((scenes, record.scene), (tasks, record.task)):
        entry = counts.setdefault(name, [0, 0])
        entry[0] += 1
        entry[1] += record.length
    return [f"{self.role}: {self.path}, {self.source}",
            f"  selects {len(self.records)} of {report.episodes} episodes, {steps} of "
            f"{report.steps} steps ({truncated} truncated)",
            *("  " + line for line in validate.count_table("scenes", scenes)),
            *("  " + line for line in validate.count_table("tasks", tasks))]


@dataclasses.dataclass(frozen=True)
class DataPlan:
  """Each present role's selection, the action normalisation and the problems found."""

  selections: dict[str, RoleSelection]
  normalization: str
  action_bounds: ActionBounds | None
  bounds_source: str
  problems: list[str]

  def format_text(self) -> str:
    lines = []
    for selection in self.selections.values():
      lines += selection.format_text()
    lines.append(f"action normalisation: {self.normalization} ({self.bounds_source})")
    if self.action_bounds is not None:
      lines += [f"  low  {_numbers(self.action_bounds.low)}",
                f"  high {_numbers(self.action_bounds.high)}"]
      statistics_of = self.selections.get("prior") or self.selections.get("target")
      statistics = statistics_of.index.report.statistics if statistics_of else None
      clipping = statistics.clipping_for(self.action_bounds) if statistics else None
      if clipping is not None:
        lines.append(f"  clips {clipping.steps} of the {statistics.steps} steps of "
                     f"{statistics_of.path} ({100.0 * clipping.steps / statistics.steps:.1f}%) "
                     f"to [-1, 1]")
    if self.problems:
      lines.append(f"refused: {len(self.problems)} problem(s):")
      lines += [f"  - {problem}" for problem in self.problems]
    else:
      lines.append("checks: passed (every role selects episodes; no episode is in two roles)")
    return "\n".join(lines)


def episode_filter(data_config: Any, role: str) -> EpisodeFilter:
  """data.<role>_filter (a dict of EpisodeFilter fields; lists become tuples); the held-out
  episodes use the target filter."""
  role = "target" if role == "heldout" else role
  fields = data_config.get(f"{role}_filter") or {}
  unknown = sorted(set(fields) - {field.name for field in dataclasses.fields(EpisodeFilter)})
  if unknown:
    raise ValueError(f"data.{role}_filter: unknown fields {unknown}; EpisodeFilter has "
                     f"{[field.name for field in dataclasses.fields(EpisodeFilter)]}")
  return EpisodeFilter(**{key: tuple(value) if isinstance(value, (list, tuple)) else value
                          for key, value in fields.items()})


def _require_exists(path: str) -> None:
  if not os.path.exists(path):
    raise FileNotFoundError(f"dataset {path!r} does not exist: data.prior_path / target_path / "
                            "heldout_path name bridge-layout RLDS datasets "
                            "'<tfds data_dir>/<name>' (docs/data.md)")


def load_role_index(data_config: Any, path: str, **kwargs) -> DatasetIndex:
  """The validated index of the RLDS dataset at `path` ("<tfds data_dir>/<name>")."""
  _require_exists(path)
  data_dir, name = os.path.split(os.path.normpath(path))
  return index_lib.load_index(
      data_dir, name, image_size=data_config.get("stored_image_size",
                                                 layout_lib.BRIDGE_IMAGE_SIZE),
      num_threads=data_config.get("num_threads", 2), **kwargs)


def action_bounds(data_config: Any) -> ActionBounds:
  """The raw bounds mapped to [-1, 1], as data.action_normalization chooses.

  "fixed" (the default when the key is absent): data.action_low / data.action_high, by default
  the WidowX 250's. "dataset": the 1st and 99th percentiles of the prior dataset's actions (the
  target's when there is no prior), gripper 0..1 (`statistics.ActionStatistics`); rlds only,
  and refused when data.action_low / action_high were changed from the WidowX defaults (they
  would silently go unused).
  """
  normalization = data_config.get("action_normalization") or "fixed"
  if normalization not in NORMALIZATIONS:
    raise ValueError(f"data.action_normalization must be one of {NORMALIZATIONS}, got "
                     f"{normalization!r}")
  default = ActionBounds()
  fixed = ActionBounds(tuple(data_config.get("action_low") or default.low),
                       tuple(data_config.get("action_high") or default.high))
  if normalization == "fixed":
    return fixed
  if fixed != default:
    raise ValueError(f"data.action_low / data.action_high ({list(fixed.low)} / "
                     f"{list(fixed.high)}) would not be used: they apply to "
                     "data.action_normalization='fixed', and 'dataset' takes the bounds from the "
                     "data; choose 'fixed' or leave them at the WidowX defaults")
  if data_config.get("format") != "rlds":
    raise ValueError(f"data.action_normalization='dataset' needs data.format='rlds' (the "
                     f"statistics live in the RLDS metadata index), got "
                     f"{data_config.get('format')!r}; use 'fixed'")
  path = data_config.get("prior_path") or data_config.get("target_path")
  if not path:
    raise ValueError("data.action_normalization='dataset' needs data.prior_path or "
                     "data.target_path: the bounds come from that dataset's statistics")
  statistics = load_role_index(data_config, path).report.statistics
  if statistics is None:
    raise ValueError(f"data.action_normalization='dataset': dataset {path} holds no action to "
                     "compute bounds from")
  try:
    return statistics.dataset_bounds()
  except ValueError as error:
    raise ValueError(f"data.action_normalization='dataset': dataset {path}: {error}") from None


def make_plan(data_config: Any) -> DataPlan:
  """The selection of every role of an RLDS data config and the problems it has (validation
  problems of a dataset raise DataValidationError at once, with the validator's message)."""
  if data_config.get("format") != "rlds":
    raise ValueError(f"make_plan reads RLDS datasets (data.format='rlds'), got "
                     f"{data_config.get('format')!r}")
  roles = (("prior", "prior_path"), ("target", "target_path"), ("heldout", "heldout_path"))
  for _, key in roles:  # every missing path is named before any index is read
    if data_config.get(key):
      _require_exists(data_config.get(key))
  problems = []
  try:
    bounds, bounds_source = action_bounds(data_config), _bounds_source(data_config)
  except ValueError as error:
    bounds, bounds_source = None, "undefined"
    problems.append(str(error))
  # The indexes count the steps these bounds clip (the dataset's own bounds are always counted).
  counted = {} if bounds is None else {"action_bounds": bounds}
  selections = {}
  for role, key in roles:
    path = data_config.get(key)
    if path:
      role_filter = episode_filter(data_config, role)
      index = load_role_index(data_config, path, **counted)
      source = f"data.{'target' if role == 'heldout' else role}_filter: {role_filter.describe()}"
      selections[role] = RoleSelection(role, path, source, index,
                                       tuple(select_episodes(index.records,
                                                                       role_filter)))
  for selection in selections.values():
    if not selection.records:
      problems.append(_empty_problem(selection))
  fraction = data_config.get("heldout_fraction") or 0.0
  target = selections.get("target")
  if target is not None and "heldout" not in selections and fraction > 0 and target.records:
    kept, heldout = split_by_episode(list(target.records), fraction,
                                               data_config.get("split_seed") or 0)
    selections["target"] = dataclasses.replace(target, records=tuple(kept))
    selections["heldout"] = RoleSelection(
        "heldout", target.path, f"{fraction:g} of the target episodes (data.heldout_fraction, "
        f"data.split_seed={data_config.get('split_seed') or 0})", target.index, tuple(heldout))
    if not heldout:
      problems.append(f"heldout: data.heldout_fraction={fraction:g} of the "
                      f"{len(target.records)} target episode(s) is none: checkpoint selection "
                      "needs held-out episodes; select more target episodes, set "
                      "data.heldout_path, or set data.heldout_fraction=0")
  for first, second in (("prior", "target"), ("prior", "heldout"), ("target", "heldout")):
    if first in selections and second in selections:
      problems += _overlap_problems(selections[first], selections[second])
  return DataPlan(selections, data_config.get("action_normalization") or "fixed", bounds,
                  bounds_source, problems)


def check(data_config: Any) -> DataPlan:
  """make_plan, raising DataPlanError (every problem listed) unless the plan is sound."""
  plan = make_plan(data_config)
  if plan.problems:
    raise DataPlanError(f"the data config selects unusable data ({len(plan.problems)} "
                        "problem(s)):\n" + "\n".join(f"  - {problem}" for problem in plan.problems))
  return plan


def _empty_problem(selection: RoleSelection) -> str:
  report = selection.index.report
  return (f"{selection.role}: {selection.source} selects no episode of {selection.path} "
          f"({report.episodes} episodes; scenes: {', '.join(report.scenes) or 'none'}; tasks: "
          f"{', '.join(report.tasks) or 'none'}); change the filter "
          "(python -m launch.inspect_data shows what each role selects)")


def _overlap_problems(first: RoleSelection, second: RoleSelection) -> list[str]:
  keys = {record.key for record in first.records}
  shared = [record.key for record in second.records if record.key in keys]
  if not shared:
    return []
  fix = ("exclude them from the prior with data.prior_filter (exclude_scenes / exclude_tasks) "
         "or give the target a dataset of its own" if first.role == "prior" else
         "give data.heldout_path episodes that are not target episodes, or unset it to hold out "
         "data.heldout_fraction of the target")
  return [f"{second.role}: {len(shared)} of its {len(second.records)} episodes are also "
          f"{first.role} episodes (e.g. {shared[0]}); {fix}"]


def _bounds_source(data_config: Any) -> str:
  if (data_config.get("action_normalization") or "fixed") == "fixed":
    default = ActionBounds()
    custom = (tuple(data_config.get("action_low") or default.low) != default.low
              or tuple(data_config.get("action_high") or default.high) != default.high)
    return ("data.action_low / data.action_high" if custom else
            "the WidowX 250's: +-0.05 m, +-0.25 rad, gripper 0..1")
  path = data_config.get("prior_path") or data_config.get("target_path")
  return f"1st / 99th percentiles of {path}, gripper 0..1"


def _numbers(values) -> str:
  return "[" + ", ".join(f"{value:.4g}" for value in values) + "]"
