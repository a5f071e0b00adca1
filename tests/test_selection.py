"""Checkpoint selection: the rank metric on hand-built Q curves, scoring real checkpoints, plots."""

import json

import jax
import numpy as np
import pytest

from ptr_jax import checkpoints, selection
from ptr_jax.agents import cql
from ptr_jax.data import InMemoryDataset, TaskVocabulary, TransitionConfig
from ptr_jax.types import ActionBounds
from tests.conftest import IMAGE_SIZE, tiny_cql_config
from tests.data.toy_bridge import make_episode


def test_ranks_average_ties():
  np.testing.assert_array_equal(selection.ranks([10.0, 30.0, 20.0, 30.0]), [0, 2.5, 1, 2.5])


@pytest.mark.parametrize("curve, expected", [
    (np.arange(10.0), 1.0),                        # rising: what a good critic shows
    (np.exp(np.arange(10.0)), 1.0),                # any monotone rise, whatever its scale
    (-np.arange(10.0), -1.0),                      # falling
    (np.full(10, 3.0), 0.0),                       # flat: a collapsed critic shows nothing
    (np.array([0.0, 1.0, 0.0, 1.0]), 0.4472135955),  # ties: Pearson on average ranks
    (np.array([5.0]), 0.0),                        # too short to rank
])
def test_trajectory_score_on_hand_built_curves(curve, expected):
  assert selection.trajectory_score(curve) == pytest.approx(expected)
  # Invariant to the scale and offset of Q.
  assert selection.trajectory_score(1e3 * curve - 7.0) == pytest.approx(expected)


def test_selection_score_averages_trajectories_and_selects_the_best():
  rising, noisy_rise = np.linspace(-1, 9, 8), np.array([0.0, 2.0, 1.0, 3.0, 5.0, 4.0])
  score, per_trajectory = selection.selection_score([rising, noisy_rise])
  assert per_trajectory[0] == pytest.approx(1.0)
  assert per_trajectory[1] == pytest.approx(selection.spearman(noisy_rise, np.arange(6)))
  assert score == pytest.approx(np.mean(per_trajectory))

  scores = [selection.CheckpointScore(step, value, [value], [rising])
            for step, value in ((10, 0.2), (20, 0.9), (30, 0.9), (40, -0.5))]
  assert selection.select_best(scores).step == 30  # ties go to the later checkpoint
  with pytest.raises(ValueError, match="NaN"):
    selection.trajectory_score(np.array([0.0, np.nan]))


def test_score_checkpoints_plots_and_writes_the_selection(tmp_path):
  config = tiny_cql_config()
  vocab = TaskVocabulary.build(["open drawer"], num_placeholders=2)
  transitions = TransitionConfig(image_size=IMAGE_SIZE)
  heldout = InMemoryDataset.from_episodes(
      [make_episode(i, "bridge_data_v2", "toykitchen2", "open_drawer", "", length,
                    image_size=IMAGE_SIZE) for i, length in ((0, 5), (1, 9))],
      vocab=vocab, config=transitions)
  state = cql.create(config, jax.random.key(0),
                     checkpoints.example_batch(config, vocab_size=vocab.size,
                                               image_size=IMAGE_SIZE))
  metadata = {"agent_config": checkpoints.config_to_json(config), "vocab": vocab.to_dict(),
              "action_bounds": checkpoints.action_bounds_to_json(ActionBounds()),
              "image_size": IMAGE_SIZE}
  for step, scale in ((5, 1.0), (10, -1.0)):
    scaled = state.replace(params={**state.params, "critic": jax.tree.map(
        lambda leaf, s=scale: leaf * s, state.params["critic"])})
    checkpoints.save(tmp_path, scaled, step=step, metadata=metadata, data_state=None)

  trajectories = heldout.trajectories()
  scores = selection.score_checkpoints(str(tmp_path), trajectories)
  assert [score.step for score in scores] == [5, 10]
  assert [curve.shape for curve in scores[0].q_curves] == [(5,), (9,)]
  # The curves are the ensemble minimum of cql.q_values on the trajectory's own actions.
  trajectory = trajectories[1]
  expected = cql.q_values(state, trajectory.images, trajectory.states, trajectory.tasks,
                          trajectory.actions, config=config).min(axis=0)
  np.testing.assert_allclose(scores[0].q_curves[1], expected, rtol=1e-5, atol=1e-6)
  for score in scores:
    assert -1.0 <= score.score <= 1.0
    assert score.score == pytest.approx(selection.selection_score(score.q_curves)[0])

  best = selection.select_best(scores)
  record = selection.write_selection(str(tmp_path / "selection"), scores, best)
  with open(tmp_path / "selection" / selection.SELECTION_FILE) as file:
    assert json.load(file)["selected_step"] == best.step == record["selected_step"]
  with open(tmp_path / "selection" / selection.PLOT_FILE, "rb") as file:
    assert file.read(8) == b"\x89PNG\r\n\x1a\n"

  with pytest.raises(ValueError, match="needs a critic"):
    selection.q_curves(state, trajectories, agent_config=tiny_cql_config(**{"kind": "bc"}))
