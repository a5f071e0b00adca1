"""Action statistics: percentiles, the dataset bounds they give, and the steps each bound clips."""

import json

import numpy as np
import pytest

from ptr_jax.data import ActionStatistics
from ptr_jax.types import ActionBounds

# 101 evenly spaced values in [-a, a] per continuous dimension: value i is -a + 2a * i / 100, so
# the 1st and 99th percentiles are exactly values 1 and 99, -0.98a and 0.98a.
HALF_RANGES = (0.1, 0.05, 0.02, 0.3, 0.25, 0.5)


def _actions() -> np.ndarray:
  steps = np.arange(101)
  columns = [np.linspace(-a, a, 101) for a in HALF_RANGES] + [steps % 2]
  return np.stack(columns, axis=1).astype(np.float32)


def test_percentiles_and_dataset_bounds():
  statistics = ActionStatistics.from_actions(_actions())
  assert statistics.steps == 101
  np.testing.assert_allclose(statistics.p01[:6], [-0.98 * a for a in HALF_RANGES], rtol=1e-6)
  np.testing.assert_allclose(statistics.p99[:6], [0.98 * a for a in HALF_RANGES], rtol=1e-6)
  np.testing.assert_allclose(statistics.min[:6], [-a for a in HALF_RANGES], rtol=1e-6)
  np.testing.assert_allclose(statistics.mean, [0, 0, 0, 0, 0, 0, 50 / 101], atol=1e-7)
  bounds = statistics.dataset_bounds()
  np.testing.assert_allclose(bounds.low, [-0.98 * a for a in HALF_RANGES] + [0.0], rtol=1e-6)
  np.testing.assert_allclose(bounds.high, [0.98 * a for a in HALF_RANGES] + [1.0], rtol=1e-6)
  # The percentiles map to -1 and 1, the median to 0; the gripper keeps 0 -> -1, 1 -> 1.
  normalized = bounds.normalize(_actions())
  np.testing.assert_allclose(normalized[[1, 50, 99], :6], [[-1] * 6, [0] * 6, [1] * 6], atol=1e-5)
  np.testing.assert_array_equal(normalized[:4, 6], [-1, 1, -1, 1])


def test_clipped_steps_per_set_of_bounds():
  statistics = ActionStatistics.from_actions(_actions())
  dataset = statistics.clipping_for(statistics.dataset_bounds())
  assert dataset.name == "dataset"
  assert dataset.per_dim == (2, 2, 2, 2, 2, 2, 0) and dataset.steps == 2  # values 0 and 100
  widowx = statistics.clipping_for(ActionBounds())
  assert widowx.name == "widowx"
  # dx beyond +-0.05: values 0-24 and 76-100; dz, droll... Values stored exactly at a bound
  # (dy = +-0.05, dpitch = +-0.25) are not clipped and not counted.
  assert widowx.per_dim == (50, 0, 0, 18, 0, 50, 0) and widowx.steps == 50


def test_requested_bounds_are_counted_too():
  wide = ActionBounds((-0.2,) * 6 + (0.0,), (0.2,) * 6 + (1.0,))
  statistics = ActionStatistics.from_actions(_actions(), requested=[wide])
  requested = statistics.clipping_for(wide)
  assert requested.name == "requested"
  # droll (step 0.006) exceeds 0.2 for 2 * 17 values, dpitch (0.005) for 2 * 10, dyaw (0.01)
  # for 2 * 30; every step beyond on droll or dpitch is beyond on dyaw too.
  assert requested.per_dim == (0, 0, 0, 34, 20, 60, 0) and requested.steps == 60
  assert statistics.clipping_for(ActionBounds((-1.0,) * 7, (1.0,) * 7)) is None


def test_constant_dimension_has_no_dataset_bounds():
  actions = _actions()
  actions[:, 4] = 0.0
  statistics = ActionStatistics.from_actions(actions)
  with pytest.raises(ValueError, match=r"action\[4\] has equal 1st and 99th percentiles \(0\).*"
                     r"action_normalization='fixed'"):
    statistics.dataset_bounds()
  assert [clipping.name for clipping in statistics.clipping] == ["widowx"]
  assert "dataset: undefined: action[4]" in "\n".join(statistics.format_text())


def test_json_round_trip_and_text():
  statistics = ActionStatistics.from_actions(_actions())
  restored = ActionStatistics.from_json(json.loads(json.dumps(statistics.to_json())))
  assert restored == statistics
  assert restored.dataset_bounds() == statistics.dataset_bounds()
  text = "\n".join(statistics.format_text())
  assert "dataset (p1..p99, gripper 0..1)" in text and "2 of 101 steps (2.0%) clipped" in text
  assert "fixed (WidowX 250)" in text and "50 of 101 steps (49.5%) clipped" in text


def test_refuses_empty_or_non_finite_actions():
  with pytest.raises(ValueError, match="finite actions"):
    ActionStatistics.from_actions(np.zeros((0, 7)))
  with pytest.raises(ValueError, match="finite actions"):
    ActionStatistics.from_actions(np.full((3, 7), np.nan))
