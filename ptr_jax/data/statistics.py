"""Action statistics of a dataset and the normalisation bounds they give (numpy only).

Real robot actions are data, not a contract: BridgeData holds ordinary rotation deltas beyond the
WidowX's nominal +-0.25 rad, so a magnitude is never a validation problem. Instead the metadata
index records, per action dimension, min / max / mean / std and the 1st and 99th percentiles,
and how many steps fall outside each candidate set of normalisation bounds (those actions are
clipped to [-1, 1] by `ActionBounds.normalize`). Two normalisations exist:

  "dataset"  per dimension [1st, 99th percentile] of the dataset's actions, as Octo's "bounds"
             normalisation; the gripper keeps its command range 0..1 (1 = open), since clipping
             it to percentiles would make full opening or closing unreachable. The default of
             the real-robot configs: it fits whatever the robot recorded.
  "fixed"    given bounds, by default the WidowX 250's (+-0.05 m, +-0.25 rad, gripper 0..1);
             the simulator's actions are generated inside them.

The statistics live in the index cache, so they are computed once per dataset; the bounds a
run uses go into every checkpoint (`checkpoints` metadata "action_bounds").
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from ptr_jax.types import ActionBounds

NORMALIZATIONS = ("dataset", "fixed")
PERCENTILES = (1.0, 99.0)
GRIPPER_DIM = 6
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")


@dataclasses.dataclass(frozen=True)
class Clipping:
  """How much of a dataset one set of raw bounds clips.

  name: "dataset", "widowx" or "requested" (bounds a caller asked about, e.g. a config's
    data.action_low / action_high). steps: steps with at least one dimension outside;
    per_dim: steps outside, per dimension.
  """

  name: str
  low: tuple[float, ...]
  high: tuple[float, ...]
  steps: int
  per_dim: tuple[int, ...]

  def matches(self, bounds: ActionBounds) -> bool:
    return (tuple(self.low), tuple(self.high)) == (tuple(bounds.low), tuple(bounds.high))


@dataclasses.dataclass(frozen=True)
class ActionStatistics:
  """Per-dimension statistics of every finite action of a dataset (A dims, `steps` rows).

  dataset_bounds_problem: why the "dataset" bounds are undefined ("" when they are defined).
  clipping: the steps clipped by the dataset bounds (when defined), the WidowX bounds and any
    requested bounds.
  """

  steps: int
  min: tuple[float, ...]
  max: tuple[float, ...]
  mean: tuple[float, ...]
  std: tuple[float, ...]
  p01: tuple[float, ...]
  p99: tuple[float, ...]
  dataset_bounds_problem: str
  clipping: tuple[Clipping, ...]

  @classmethod
  def from_actions(cls, actions: np.ndarray,
                   requested: Sequence[ActionBounds] = ()) -> "ActionStatistics":
    """Statistics of (N >= 1, A) finite raw actions, with clipping counts for the dataset and
    WidowX bounds and for each of `requested`."""
    actions = np.asarray(actions, np.float32)
    if actions.ndim != 2 or actions.shape[0] == 0 or not np.isfinite(actions).all():
      raise ValueError(f"ActionStatistics.from_actions: expected (N >= 1, A) finite actions, got "
                       f"shape {actions.shape}")
    as_float = actions.astype(np.float64)
    p01, p99 = np.percentile(as_float, PERCENTILES, axis=0)
    low, high, problem = _percentile_bounds(p01, p99)
    candidates = [("widowx", ActionBounds())] + [("requested", bounds) for bounds in requested]
    if not problem:
      candidates.insert(0, ("dataset", ActionBounds(low, high)))
    clipping, seen = [], []
    for name, bounds in candidates:
      key = (bounds.low, bounds.high)
      if key not in seen:
        seen.append(key)
        clipping.append(_clipping(name, actions, bounds))
    return cls(steps=int(actions.shape[0]), min=_floats(actions.min(axis=0)),
               max=_floats(actions.max(axis=0)), mean=_floats(as_float.mean(axis=0)),
               std=_floats(as_float.std(axis=0)), p01=_floats(p01), p99=_floats(p99),
               dataset_bounds_problem=problem, clipping=tuple(clipping))

  def dataset_bounds(self) -> ActionBounds:
    """The "dataset" normalisation bounds; ValueError saying why when they are undefined."""
    if self.dataset_bounds_problem:
      raise ValueError(self.dataset_bounds_problem)
    clipping = next(clipping for clipping in self.clipping if clipping.name == "dataset")
    return ActionBounds(tuple(clipping.low), tuple(clipping.high))

  def clipping_for(self, bounds: ActionBounds) -> Clipping | None:
    """The clipping counts of `bounds`, if they were computed."""
    return next((clipping for clipping in self.clipping if clipping.matches(bounds)), None)

  def to_json(self) -> dict:
    return dataclasses.asdict(self)

  @classmethod
  def from_json(cls, data: dict) -> "ActionStatistics":
    data = dict(data)
    clipping = tuple(Clipping(**{**entry, "low": tuple(entry["low"]), "high": tuple(entry["high"]),
                                 "per_dim": tuple(entry["per_dim"])})
                     for entry in data.pop("clipping"))
    return cls(**{key: value if isinstance(value, (str, int)) else tuple(value)
                  for key, value in data.items()}, clipping=clipping)

  def format_text(self) -> list[str]:
    """The statistics table and one clipping line per set of bounds."""
    names = ACTION_NAMES if len(self.min) == len(ACTION_NAMES) else [
        str(dim) for dim in range(len(self.min))]
    lines = [f"actions ({self.steps} finite steps):",
             "  " + "".join(f"{label:>10}" for label in ("dim", "min", "p1", "p99", "max", "std"))]
    for dim, name in enumerate(names):
      values = (self.min[dim], self.p01[dim], self.p99[dim], self.max[dim], self.std[dim])
      lines.append("  " + f"{name:>10}" + "".join(f"{value:>10.4g}" for value in values))
    lines.append("normalisation bounds (actions outside them are clipped to [-1, 1]):")
    if self.dataset_bounds_problem:
      lines.append(f"  dataset: undefined: {self.dataset_bounds_problem}")
    for clipping in self.clipping:
      label = {"dataset": "dataset (p1..p99, gripper 0..1)", "widowx": "fixed (WidowX 250)",
               "requested": "fixed (requested)"}[clipping.name]
      share = 100.0 * clipping.steps / max(1, self.steps)
      lines += [f"  {label}: {clipping.steps} of {self.steps} steps ({share:.1f}%) clipped",
                f"    low  {_numbers(clipping.low)}", f"    high {_numbers(clipping.high)}"]
    return lines


def _percentile_bounds(p01: np.ndarray, p99: np.ndarray
                       ) -> tuple[tuple[float, ...], tuple[float, ...], str]:
  """(low, high, problem): the percentiles, with the gripper's command range."""
  low, high = [float(value) for value in p01], [float(value) for value in p99]
  if len(low) > GRIPPER_DIM:
    widowx = ActionBounds()
    low[GRIPPER_DIM], high[GRIPPER_DIM] = widowx.low[GRIPPER_DIM], widowx.high[GRIPPER_DIM]
  flat = [dim for dim in range(len(low)) if not high[dim] > low[dim]]
  if flat:
    dim = flat[0]
    return (), (), (f"action[{dim}] has equal 1st and 99th percentiles ({low[dim]:.6g}): the data "
                    f"give it no range to normalise; use data.action_normalization='fixed' "
                    f"(data.action_low / data.action_high, default the WidowX bounds)")
  return tuple(low), tuple(high), ""


def _clipping(name: str, actions: np.ndarray, bounds: ActionBounds) -> Clipping:
  # Compared in float32, as ActionBounds.normalize computes: an action stored exactly at a bound
  # (float32(0.05)) is not clipped and must not be counted.
  outside = ((actions < np.asarray(bounds.low, np.float32))
             | (actions > np.asarray(bounds.high, np.float32)))
  return Clipping(name=name, low=tuple(bounds.low), high=tuple(bounds.high),
                  steps=int(outside.any(axis=1).sum()),
                  per_dim=tuple(int(count) for count in outside.sum(axis=0)))


def _floats(values: np.ndarray) -> tuple[float, ...]:
  return tuple(float(value) for value in values)


def _numbers(values) -> str:
  return "[" + ", ".join(f"{value:.4g}" for value in values) + "]"
