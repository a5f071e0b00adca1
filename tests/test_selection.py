"""Checkpoint selection: the rank metric on hand-built Q curves, scoring real checkpoints, plots."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ptr_jax import checkpoints, compatibility, selection, selection_measures, training_data
from ptr_jax.agents import bc, cql
from ptr_jax.data import InMemoryDataset, TaskVocabulary, TransitionConfig
from ptr_jax.types import ActionBounds
from tests.conftest import IMAGE_SIZE, heldout_action_mse, tiny_bc_config, tiny_cql_config
from tests.data.toy_bridge import make_episode


def test_rank_correlations_on_hand_computed_values():
  # Ties share their mean rank: ranks (0, 2.5, 1, 2.5) against (0, 1, 2, 3), r = 3 / sqrt(22.5).
  assert selection_measures.spearman([10.0, 30.0, 20.0, 30.0], [0, 1, 2, 3]) == pytest.approx(
      3 / np.sqrt(22.5))
  assert selection_measures.pearson([1.0, 2.0, 4.0], [1.0, 3.0, 2.0]) == pytest.approx(
      1 / np.sqrt(28 / 3))
  for correlation in (selection_measures.spearman, selection_measures.pearson):
    assert correlation([2.0, 2.0, 2.0], [1.0, 2.0, 3.0]) == 0.0  # constant: undefined, 0
    assert correlation([1.0], [2.0]) == 0.0  # too short
    with pytest.raises(ValueError, match="two \\(T,\\) sequences"):
      correlation([1.0, 2.0], [1.0, 2.0, 3.0])
  with pytest.raises(ValueError, match="NaN or Inf"):
    selection_measures.spearman([1.0, np.nan], [1.0, 2.0])


@pytest.mark.parametrize("curve, expected", [
    (np.arange(10.0), 1.0),                        # rising: what a good critic shows
    (np.exp(np.arange(10.0)), 1.0),                # any monotone rise, whatever its scale
    (-np.arange(10.0), -1.0),                      # falling
    (np.full(10, 3.0), 0.0),                       # flat: a collapsed critic shows nothing
    (np.array([0.0, 1.0, 0.0, 1.0]), 0.4472135955),  # ties: Pearson on average ranks
    (np.array([5.0]), 0.0),                        # too short to rank
])
def test_trajectory_score_on_hand_built_curves(curve, expected):
  assert selection_measures.trajectory_score(curve) == pytest.approx(expected)
  # Invariant to the scale and offset of Q.
  assert selection_measures.trajectory_score(1e3 * curve - 7.0) == pytest.approx(expected)


def test_flip_gripper_negates_only_the_last_dimension():
  actions = jnp.array([[0.5, -0.25, 1.0], [0.125, 0.75, -1.0]])
  np.testing.assert_array_equal(selection_measures.flip_gripper(actions),
                                [[0.5, -0.25, -1.0], [0.125, 0.75, 1.0]])


def test_approach_steps_end_at_each_demos_first_close():
  gripper = lambda *commands: np.stack([np.zeros(len(commands)), commands], axis=-1)
  masks = selection_measures.approach_steps([gripper(1, 1, -1, 1), gripper(-1, 1), gripper(1, 1)])
  assert [mask.tolist() for mask in masks] == [[True, True, False, False], [False, False],
                                               [True, True]]  # never closes: all its steps


def test_critic_pulls_to_demo_counts_gradients_pointing_at_the_demo():
  actions = [np.array([[0.0, 0.0], [0.5, 0.5]]), np.array([[1.0, -1.0]])]
  demos = [np.array([[1.0, 0.0], [0.5, 0.0]]), np.array([[0.0, -1.0]])]
  # Toward the demo (+x), away from it (+y against -y), and orthogonal (+y against -x).
  gradients = [np.array([[2.0, 0.0], [0.0, 1.0]]), np.array([[0.0, 1.0]])]
  assert selection_measures.critic_pulls_to_demo(gradients, actions, demos) == pytest.approx(1 / 3)


def test_selection_score_averages_trajectories_and_selects_the_best():
  rising, noisy_rise = np.linspace(-1, 9, 8), np.array([0.0, 2.0, 1.0, 3.0, 5.0, 4.0])
  score, per_trajectory = selection_measures.selection_score([rising, noisy_rise])
  assert per_trajectory[0] == pytest.approx(1.0)
  assert per_trajectory[1] == pytest.approx(selection_measures.spearman(noisy_rise, np.arange(6)))
  assert score == pytest.approx(np.mean(per_trajectory))

  scores = [selection_measures.CheckpointScore(step, value, [value], [rising])
            for step, value in ((10, 0.2), (20, 0.9), (30, 0.9), (40, -0.5))]
  assert selection.select_best(scores).step == 30  # ties go to the later checkpoint
  with pytest.raises(ValueError, match="NaN"):
    selection_measures.trajectory_score(np.array([0.0, np.nan]))


def _heldout_and_checkpoints(tmp_path, agent, config, subtree: str, scales):
  """Two held-out trajectories (5 and 9 steps) and one checkpoint per scale, whose `subtree`
  parameters are the initial ones times the scale; returns (trajectories, {step: state})."""
  vocab = TaskVocabulary.build(["open drawer"], num_placeholders=2)
  heldout = InMemoryDataset.from_episodes(
      [make_episode(i, "bridge_data_v2", "toykitchen2", "open_drawer", "", length,
                    image_size=IMAGE_SIZE) for i, length in ((0, 5), (1, 9))],
      vocab=vocab, config=TransitionConfig(image_size=IMAGE_SIZE))
  state = agent.create(config, jax.random.key(0),
                       checkpoints.example_batch(config, vocab_size=vocab.size,
                                                 image_size=IMAGE_SIZE))
  metadata = {"agent_config": compatibility.config_to_json(config), "vocab": vocab.to_dict(),
              "action_bounds": compatibility.action_bounds_to_json(ActionBounds()),
              "image_size": IMAGE_SIZE}
  states = {}
  for step, scale in scales:
    states[step] = state.replace(params={**state.params, subtree: jax.tree.map(
        lambda leaf, s=scale: leaf * s, state.params[subtree])})
    checkpoints.save(tmp_path, states[step], step=step, metadata=metadata, data_state=None)
  return heldout.trajectories(), states


def test_score_checkpoints_plots_and_writes_the_selection(tmp_path):
  config = tiny_cql_config()
  trajectories, states = _heldout_and_checkpoints(tmp_path, cql, config, "critic",
                                                  ((5, 1.0), (10, -1.0)))
  state = states[5]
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
    assert score.score == pytest.approx(selection_measures.selection_score(score.q_curves)[0])
  # The actor's held-out action MSE is recorded beside the Q score (the critic scaling leaves
  # the policy as it was).
  expected_mse = heldout_action_mse(cql, state, trajectories, config)
  assert [score.action_mse for score in scores] == pytest.approx([expected_mse] * 2, rel=1e-5)
  # Per action dimension: the mean over trajectories of each dimension's squared error.
  expected_per_dim = np.mean([((np.asarray(cql.sample_actions(
      state, t.images, t.states, t.tasks, config=config)) - t.actions) ** 2).mean(axis=0)
                              for t in trajectories], axis=0)
  assert scores[0].action_mse_per_dim == pytest.approx(expected_per_dim, rel=1e-5)
  assert np.mean(scores[0].action_mse_per_dim) == pytest.approx(scores[0].action_mse)
  # And the share of steps at which the critic ranks the demonstrated action above the actor's.
  fractions = []
  for score in scores:
    checkpoint = states[score.step]
    demo_q, actor_q = [], []
    for t in trajectories:
      actor_actions = cql.sample_actions(checkpoint, t.images, t.states, t.tasks, config=config)
      for q, actions in ((demo_q, t.actions), (actor_q, actor_actions)):
        q.append(cql.q_values(checkpoint, t.images, t.states, t.tasks, actions,
                              config=config).min(axis=0))
    expected = np.mean(np.concatenate(demo_q) > np.concatenate(actor_q))
    fractions.append(expected)
    assert score.critic_prefers_demo == pytest.approx(expected)
  assert any(0 < fraction < 1 for fraction in fractions)  # a mixed ranking: direction checked
  # And against the demonstrated action with the gripper command (the last dimension) negated.
  for score in scores:
    checkpoint = states[score.step]
    demo_q, flipped_q = [], []
    for t in trajectories:
      flipped = np.asarray(t.actions).copy()
      flipped[:, -1] *= -1.0
      for q, actions in ((demo_q, t.actions), (flipped_q, flipped)):
        q.append(cql.q_values(checkpoint, t.images, t.states, t.tasks, actions,
                              config=config).min(axis=0))
    assert score.critic_prefers_demo_gripper == pytest.approx(
        np.mean(np.concatenate(demo_q) > np.concatenate(flipped_q)))
    # And on each demo's approach alone: its steps before the first close (gripper < 0).
    approach_demo, approach_flipped = [], []
    for t, q, q_flip in zip(trajectories, demo_q, flipped_q):
      gripper = np.asarray(t.actions)[:, -1]
      first_close = next((i for i, g in enumerate(gripper) if g < 0), len(gripper))
      approach_demo.append(np.asarray(q)[:first_close])
      approach_flipped.append(np.asarray(q_flip)[:first_close])
    approach_steps = sum(len(q) for q in approach_demo)
    assert 0 < approach_steps < sum(len(q) for q in demo_q)  # a part of the steps: checked
    assert score.critic_prefers_demo_gripper_approach == pytest.approx(
        np.mean(np.concatenate(approach_demo) > np.concatenate(approach_flipped)))
  # And whether dQ/da at the actor's action points toward the demonstrated action, the gradient
  # taken by central differences along a_demo - a_actor.
  for score in scores:
    checkpoint = states[score.step]
    pulls = []
    for t in trajectories:
      actor_actions = np.asarray(cql.sample_actions(checkpoint, t.images, t.states, t.tasks,
                                                    config=config))
      toward = (np.asarray(t.actions) - actor_actions) * 1e-2
      q_ahead, q_behind = [cql.q_values(checkpoint, t.images, t.states, t.tasks,
                                        actor_actions + sign * toward, config=config).min(axis=0)
                           for sign in (1.0, -1.0)]
      pulls.append(np.asarray(q_ahead - q_behind) > 0)
    assert score.critic_pulls_to_demo == pytest.approx(np.mean(np.concatenate(pulls)))
  assert any(0 < score.critic_pulls_to_demo < 1 for score in scores)
  # The actor's actions themselves, kept for actions.png (not for the JSON).
  np.testing.assert_allclose(scores[0].actions[1], cql.sample_actions(
      state, trajectory.images, trajectory.states, trajectory.tasks, config=config),
                             rtol=1e-5, atol=1e-6)
  assert [actions.shape for actions in scores[1].actions] == [t.actions.shape
                                                              for t in trajectories]

  best = selection.select_best(scores)
  record = selection.write_selection(str(tmp_path / "selection"), scores, best,
                                     demo_actions=[t.actions for t in trajectories])
  with open(tmp_path / "selection" / selection.SELECTION_FILE) as file:
    stored = json.load(file)
  assert stored["selected_step"] == best.step == record["selected_step"]
  assert stored["metric"] == selection.METRICS["cql"]
  assert stored["selected_action_mse"] == pytest.approx(expected_mse, rel=1e-5)
  assert stored["selected_critic_prefers_demo"] == best.critic_prefers_demo
  assert stored["selected_critic_prefers_demo_gripper"] == best.critic_prefers_demo_gripper
  assert stored["selected_critic_pulls_to_demo"] == best.critic_pulls_to_demo
  assert stored["selected_critic_prefers_demo_gripper_approach"] == (
      best.critic_prefers_demo_gripper_approach)
  assert stored["checkpoints"][0]["critic_prefers_demo_gripper"] == (
      scores[0].critic_prefers_demo_gripper)
  assert stored["selected_action_mse_per_dim"] == best.action_mse_per_dim
  assert "actions" not in stored["checkpoints"][0]
  for plot in (selection.PLOT_FILE, selection.ACTIONS_PLOT_FILE):
    with open(tmp_path / "selection" / plot, "rb") as file:
      assert file.read(8) == b"\x89PNG\r\n\x1a\n"

  with pytest.raises(ValueError, match="needs a critic"):
    selection_measures.q_curves(state, trajectories, agent_config=tiny_cql_config(**{"kind": "bc"}))


@pytest.mark.parametrize("policy_kind", ["deterministic", "autoregressive"])
def test_bc_checkpoints_are_selected_by_their_heldout_action_mse(tmp_path, policy_kind):
  """The paper's BC selection: the lowest action MSE on held-out demos, as -MSE scores."""
  config = tiny_bc_config(policy_kind)
  trajectories, states = _heldout_and_checkpoints(tmp_path, bc, config, "policy",
                                                  ((4, 1.0), (8, 0.0), (12, 3.0)))
  scores = selection.score_checkpoints(str(tmp_path), trajectories)
  expected = {step: heldout_action_mse(bc, state, trajectories, config)
              for step, state in states.items()}
  assert len(set(np.round(list(expected.values()), 6))) == 3  # the checkpoints differ
  for score in scores:
    assert score.action_mse == pytest.approx(expected[score.step], rel=1e-5)
    assert score.score == pytest.approx(-score.action_mse)
    assert np.mean(score.per_trajectory) == pytest.approx(score.score)
    assert score.q_curves == []
  best = selection.select_best(scores)
  assert best.step == min(expected, key=expected.get)
  record = selection.write_selection(str(tmp_path / "selection"), scores, best, kind="bc")
  assert record["metric"] == selection.METRICS["bc"] and record["selected_step"] == best.step
  with open(tmp_path / "selection" / selection.MSE_PLOT_FILE, "rb") as file:
    assert file.read(8) == b"\x89PNG\r\n\x1a\n"
  assert not (tmp_path / "selection" / selection.PLOT_FILE).exists()
  with pytest.raises(ValueError, match="unknown agent kind 'sac'"):
    selection.write_selection(str(tmp_path / "selection"), scores, best, kind="sac")


def test_gripper_sweep_sets_only_the_gripper_on_the_approach_steps(tmp_path):
  from experiments.probes import gripper_q

  config = tiny_cql_config()
  trajectories, states = _heldout_and_checkpoints(tmp_path, cql, config, "critic", ((5, 1.0),))
  state = states[5]
  grid = np.array([-1.0, 0.0, 1.0])
  masks = selection_measures.approach_steps([t.actions for t in trajectories])
  swept = gripper_q.gripper_sweep(state, config, trajectories, grid, base="demo")
  assert swept.shape == (sum(int(mask.sum()) for mask in masks), 3)
  # The first approach step's row: Q at the demo's arm action with each gripper value.
  t, first = next((t, int(np.argmax(m))) for t, m in zip(trajectories, masks) if m.any())
  for column, g in enumerate(grid):
    action = np.asarray(t.actions[first:first + 1]).copy()
    action[:, -1] = g
    expected = cql.q_values(state, t.images[first:first + 1], t.states[first:first + 1],
                            t.tasks[first:first + 1], action, config=config).min(axis=0)
    assert swept[0, column] == pytest.approx(float(expected[0]), rel=1e-5, abs=1e-5)
  actor = gripper_q.gripper_sweep(state, config, trajectories, grid, base="actor")
  assert actor.shape == swept.shape and not np.allclose(actor, swept)  # the actor's arm differs


def test_line_sweep_runs_from_the_actors_action_to_the_demos(tmp_path):
  from experiments.probes import gripper_q

  config = tiny_cql_config()
  trajectories, states = _heldout_and_checkpoints(tmp_path, cql, config, "critic", ((5, 1.0),))
  state = states[5]
  weights = np.array([0.0, 0.5, 1.0])
  swept = gripper_q.line_sweep(state, config, trajectories, weights, approach=False)
  assert swept.shape == (sum(len(t.actions) for t in trajectories), 3)
  t = trajectories[1]  # its rows follow the first trajectory's
  step = len(trajectories[0].actions) + 2
  actor = np.asarray(cql.sample_actions(state, t.images[2:3], t.states[2:3], t.tasks[2:3],
                                        config=config))
  for column, action in enumerate((actor, (actor + t.actions[2:3]) / 2, t.actions[2:3])):
    expected = cql.q_values(state, t.images[2:3], t.states[2:3], t.tasks[2:3], action,
                            config=config).min(axis=0)
    assert swept[step, column] == pytest.approx(float(expected[0]), rel=1e-5, abs=1e-5)
  masks = selection_measures.approach_steps([t.actions for t in trajectories])
  approach = gripper_q.line_sweep(state, config, trajectories, weights, approach=True)
  assert approach.shape == (sum(int(mask.sum()) for mask in masks), 3)
  arm_only = gripper_q.line_sweep(state, config, trajectories, weights, approach=False,
                                  demo_gripper=True)
  start = np.concatenate([actor[:, :-1], t.actions[2:3, -1:]], axis=1)  # the demo's gripper
  expected = cql.q_values(state, t.images[2:3], t.states[2:3], t.tasks[2:3], start,
                          config=config).min(axis=0)
  assert arm_only[step, 0] == pytest.approx(float(expected[0]), rel=1e-5, abs=1e-5)
  np.testing.assert_allclose(arm_only[:, -1], swept[:, -1], rtol=1e-5, atol=1e-5)  # the demo's


def test_line_summary_counts_the_steps_that_prefer_the_demo_and_their_dips():
  from experiments.probes import gripper_q

  q = np.array([[0.0, -2.0, 1.0],    # prefers the demo, dips 2 below Q(0) on the way
                [1.0, 2.0, 3.0],     # prefers the demo, rises all the way
                [5.0, 4.0, 3.0]])    # prefers the actor
  summary = gripper_q.line_summary(q)
  np.testing.assert_allclose(summary["mean"], [0.0, -2.0 / 3.0, 1.0 / 3.0])  # Q(l) - Q(0)
  assert summary["prefers_demo"] == pytest.approx(2 / 3)
  assert summary["rising_where_preferred"] == pytest.approx(0.5)
  assert summary["dip_where_preferred"] == pytest.approx(-1.0)


def test_gripper_lead_finds_the_shift_of_a_command_that_switches_early():
  from experiments.probes import gripper_q

  demos = [np.repeat([True, False, True], [8, 14, 10]), np.repeat([True, False], [6, 20])]
  early = [np.concatenate([demo[3:], np.repeat(demo[-1:], 3)]) for demo in demos]  # 3 ahead
  shift, best, at_zero = gripper_q.gripper_lead(early, demos)
  assert shift == 3 and best == pytest.approx(1.0) and at_zero < 1.0
  assert gripper_q.gripper_lead(demos, demos) == (0, 1.0, 1.0)
  late = [np.concatenate([np.repeat(demo[:1], 2), demo[:-2]]) for demo in demos]
  assert gripper_q.gripper_lead(late, demos)[0] == -2


def test_gripper_commands_are_the_critics_choice_at_each_arm(tmp_path):
  from experiments.probes import gripper_q

  config = tiny_cql_config()
  trajectories, states = _heldout_and_checkpoints(tmp_path, cql, config, "critic", ((5, 1.0),))
  state = states[5]
  commands = gripper_q.gripper_commands(state, config, trajectories)
  assert [len(c) for c in commands["actor"]] == [len(t.actions) for t in trajectories]
  t = trajectories[1]
  np.testing.assert_array_equal(commands["demo"][1], np.asarray(t.actions)[:, -1] > 0)
  actor = np.asarray(cql.sample_actions(state, t.images, t.states, t.tasks, config=config))
  np.testing.assert_array_equal(commands["actor"][1], actor[:, -1] > 0)
  later = np.asarray(t.actions)[np.minimum(np.arange(len(t.actions)) + 7, len(t.actions) - 1)]
  for name, arm in (("critic at the actor's arm", actor), ("critic at the demo's arm", t.actions),
                    ("critic at the demo's arm of t + 7", later),
                    ("critic at a still arm", np.zeros_like(actor))):
    both = gripper_q.with_gripper(arm, [-1.0, 1.0])
    q = cql.q_values(state, t.images, t.states, t.tasks, both, config=config).min(axis=0)
    np.testing.assert_array_equal(commands[name][1], np.asarray(q[1] > q[0]))


def test_gripper_q_reads_the_held_out_target_or_prior_demos_a_checkpoint_names(tmp_path):
  from experiments.probes import gripper_q
  from tests.test_train import sim_experiment_config

  config, _ = sim_experiment_config(tmp_path)
  data, _ = training_data.experiment_data(config)
  metadata = {"config": compatibility.config_to_json(config), "vocab": data.vocab.to_dict()}
  lengths = {which: [len(t.actions) for t in gripper_q.demos(metadata, which)]
             for which in gripper_q.DEMOS}
  _, target, heldout = training_data.load_datasets(config.data)
  assert lengths["heldout"] == [len(t.actions) for t in heldout.trajectories()] == [9, 9]
  assert lengths["target"] == [len(t.actions) for t in target.trajectories()]
  prior = training_data.load_datasets(config.data)[0]
  assert lengths["prior"] == [len(prior.trajectories()[0].actions)]
  assert all(t.tasks.shape[1] == data.vocab.size for t in gripper_q.demos(metadata, "prior"))
