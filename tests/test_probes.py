"""The research probes' helpers (experiments/probes): features, labels, caching, fitting and the
selection summaries, on data the tests make."""

import numpy as np
import pytest

from ptr_jax.data.vocab import TaskVocabulary


def test_state_bc_features_and_demonstrator_overrides():
  from experiments.probes import state_bc
  from envs import suites

  setup = suites.get_suite("bin_sort").setup("put the red cube in the left bin")
  states = np.array([[0.2, 0.1, 0.15, 0, 0, 0.3, 1.0]], np.float32)
  poses = np.array([[[0.3, -0.1, 0.02, 1, 0, 0, 0], [0.25, 0.05, 0.02, 0, 0, 0, 1]]], np.float32)
  features = state_bc.scene_features(setup, states, poses, "objects")
  assert features.shape == (1, 7 + 2 * (3 + 3 + 4) + 2)
  np.testing.assert_allclose(features[0, 13:19], (poses[0, :, :3] - states[0, :3]).ravel(),
                             atol=1e-6)
  bin_xy = setup.scene.container_center("left bin")[:2]
  np.testing.assert_allclose(features[0, -2:], bin_xy - states[0, :2], atol=1e-6)
  assert state_bc.scene_features(setup, states, poses, "proprio").shape == (1, 7)
  # The slots layout: one task object (slot 2 empty), the distractor, one container.
  slots = state_bc.scene_features(setup, states, poses, "slots")
  assert slots.shape == (1, 7 + 3 * 11 + 2 * 3)
  task_slot, empty_slot, distractor = slots[0, 7:18], slots[0, 18:29], slots[0, 29:40]
  np.testing.assert_allclose(task_slot[:3], poses[0, 0, :3])
  np.testing.assert_allclose(task_slot[3:6], poses[0, 0, :3] - states[0, :3], atol=1e-6)
  np.testing.assert_allclose(task_slot[6:], [1, 0, 0, 0, 1])
  assert not empty_slot.any()
  np.testing.assert_allclose(distractor[:3], poses[0, 1, :3])
  np.testing.assert_allclose(slots[0, 40:], [*(bin_xy - states[0, :2]), 1, 0, 0, 0], atol=1e-6)
  # A bin-sort setup fills both task slots and both container slots in the same layout.
  sort_setup = suites.get_suite("bin_sort").setup(
      "put the red cube in the left bin and the blue cylinder in the right bin")
  sort_poses = np.concatenate([poses, poses[:, :1]], axis=1)
  sort = state_bc.scene_features(sort_setup, states, sort_poses, "slots")
  assert sort.shape == slots.shape and sort[0, 28] == 1 and sort[0, -1] == 1
  config = state_bc.demo_config(["noise=0", "speed=(0.02, 0.02)"])
  assert (config.noise, config.speed, config.gain) == (0, (0.02, 0.02), 1.0)
  with pytest.raises(ValueError, match="no field 'sped'"):
    state_bc.demo_config(["sped=(1.0, 1.0)"])


def _demo_labels(length: int):
  from ptr_jax.data.labels import TransitionConfig, label_episode

  actions = np.zeros((length, 7), np.float32)
  actions[:, 6] = 1.0
  return label_episode(actions, TransitionConfig())


def test_state_probe_transitions_reward_the_last_steps_and_shift_the_features():
  from experiments.probes import state_bc

  features = [np.arange(5, dtype=np.float32)[:, None], 10 + np.arange(4, dtype=np.float32)[:, None]]
  data = state_bc.transitions(features, [_demo_labels(5), _demo_labels(4)],
                              [np.array([1, 0], np.float32), np.array([0, 1], np.float32)])
  np.testing.assert_array_equal(data.next_features[:, 0], [1, 2, 3, 4, 4, 11, 12, 13, 13])
  np.testing.assert_array_equal(data.rewards, [-1, -1, 10, 10, 10, -1, 10, 10, 10])
  np.testing.assert_array_equal(data.masks, [1, 1, 0, 0, 0, 1, 0, 0, 0])
  np.testing.assert_array_equal(data.tasks[:, 0], [1] * 5 + [0] * 4)
  assert data.inputs.shape == (9, 3) and data.take([0, 8]).features[:, 0].tolist() == [0, 13]
  coded = state_bc.one_hot_task("b", TaskVocabulary(("a", "b", "c")))
  np.testing.assert_array_equal(coded, [0, 1, 0])


def test_state_probe_selection_summary_picks_the_best_score_and_correlates():
  from experiments.probes import state_bc

  rows = [dict(demos=5, training="finetune", seed=0, step=step, selection_score=score,
               success_rate=success, placed_rates=[placed, 0.0])
          for step, score, success, placed in [(10, 0.1, 0.0, 0.2), (20, 0.5, 0.1, 0.1),
                                               (30, 0.3, 0.2, 0.0)]]
  (summary,) = state_bc.selection_summary(rows)
  assert (summary["selected_step"], summary["selected_success"], summary["best_success"]) == (
      20, 0.1, 0.2)
  assert summary["rho_score_success"] == pytest.approx(0.5)
  assert summary["rho_score_first_placed"] == pytest.approx(-0.5)


def test_state_probe_reads_recordings_from_its_cache_until_an_input_changes(tmp_path,
                                                                            monkeypatch):
  from absl import flags
  from absl.testing import flagsaver

  from experiments.probes import state_bc
  from envs import generation, suites

  if not flags.FLAGS.is_parsed():
    flags.FLAGS.mark_as_parsed()
  calls = []
  record_jobs = generation.record_jobs
  monkeypatch.setattr(generation, "record_jobs",
                      lambda *args, **kwargs: calls.append(kwargs["seed"]) or record_jobs(
                          *args, **kwargs))
  jobs = generation.dataset_jobs(suites.get_suite("pick_place").target, "full")[:1]
  with flagsaver.flagsaver(cache_dir=str(tmp_path), workers=1):
    first = state_bc._record(jobs, 0, "test")
    again = state_bc._record(jobs, 0, "test")
    assert calls == [0] and len(list(tmp_path.iterdir())) == 1
    np.testing.assert_array_equal(again[0][1].actions, first[0][1].actions)
    np.testing.assert_array_equal(again[0][1].states, first[0][1].states)
    state_bc._record(jobs, 1, "test")  # another seed
    with flagsaver.flagsaver(demo_config=["noise=0"]):
      state_bc._record(jobs, 0, "test")  # another demonstrator
    assert calls == [0, 1, 0] and len(list(tmp_path.iterdir())) == 3
  with flagsaver.flagsaver(cache_dir="", workers=1):
    state_bc._record(jobs, 0, "test")
  assert calls == [0, 1, 0, 0]  # no cache: recorded again


@pytest.mark.parametrize("learner", ["bc", "cql"])
def test_state_probe_fits_both_phases_and_measures_the_last(learner):
  from absl import flags
  from absl.testing import flagsaver

  from experiments.probes import state_bc

  rng = np.random.default_rng(0)
  prior = state_bc.transitions([rng.normal(size=(6, 3)).astype(np.float32)], [_demo_labels(6)],
                               [np.array([1, 0], np.float32)])
  target = state_bc.transitions([rng.normal(size=(5, 3)).astype(np.float32)],
                                [_demo_labels(5)], [np.array([0, 1], np.float32)])
  if not flags.FLAGS.is_parsed():
    flags.FLAGS.mark_as_parsed()
  measured = {}

  def measure(agent, step):
    actions = agent.act(target.features, target.tasks)
    assert actions.shape == (5, 7) and np.all(np.abs(actions) <= 1)
    scores = agent.score([target], float(((actions - target.actions) ** 2).mean()))
    critic_scores = {"critic_prefers_demo", "critic_prefers_demo_gripper", "critic_pulls_to_demo",
                     "critic_prefers_demo_gripper_approach", "heldout_q_demo"}
    if learner == "cql":  # per held-out demo: Q at its and the actor's actions, its return
      curves = scores.pop("curves")
      assert {name: [len(curve) for curve in values] for name, values in curves.items()} == {
          "q_demo": [5], "q_actor": [5], "return": [5]}
      np.testing.assert_allclose(curves["return"][0],
                                 state_bc.discounted_returns(target, agent.config.discount))
      assert np.mean(curves["q_demo"][0]) == pytest.approx(scores["heldout_q_demo"])
    assert set(scores) == {"selection_score"} | (critic_scores if learner == "cql" else set())
    assert np.all(np.isfinite(list(scores.values())))
    measured[step] = actions

  with flagsaver.flagsaver(learner=learner, hidden=["8"], batch_size=8, checkpoints=3,
                           learning_rate=1e-2):
    loss = state_bc.fit([([prior], [1.0], 2), ([prior, target], [0.5, 0.5], 6)], 0, measure)
  assert list(measured) == [2, 4, 6] and np.isfinite(loss)
  assert not np.allclose(measured[2], measured[6])  # the policy trains between checkpoints


def test_state_probe_discounted_returns_follow_the_rewards_and_stop_at_terminals():
  from experiments.probes import state_bc

  features = [np.zeros((5, 1), np.float32)]
  demo = state_bc.transitions(features, [_demo_labels(5)], [np.ones(1, np.float32)])
  # Rewards -1, -1, 10, 10, 10 with the last three terminal (masks 1, 1, 0, 0, 0).
  np.testing.assert_allclose(state_bc.discounted_returns(demo, 0.5), [-1.5 + 2.5, 4.0, 10, 10, 10])


def test_selection_rules_pick_per_rule_and_skip_runs_that_never_succeed():
  from experiments.probes import selection_rules

  def row(seed, step, score, mse, success, q=None, actor=None):
    curves = None if q is None else {"q_demo": [q], "q_actor": [actor],
                                     "return": [[-3.0, -2.0, 10.0]]}
    return dict(learner="cql", demos=5, training="finetune", seed=seed, step=step,
                selection_score=score, heldout_mse=mse, success_rate=success,
                heldout_curves=curves)

  rows = [row(0, 1, 0.50, 0.3, 0.1, [0.0, 1.0, 2.0], [2.0, 1.0, 0.0]),   # linear: r < 1
          row(0, 2, 0.50, 0.1, 0.3, [0.0, 0.1, 9.0], [0.0, 1.0, 2.0]),   # shaped like G
          row(0, 3, 0.51, 0.2, 0.2, [0.0, 1.0, 2.0], [0.0, 1.0, 0.5]),
          row(1, 1, 0.9, 0.1, 0.0), row(1, 2, 0.2, 0.1, 0.0)]             # never succeeds
  (name, group), = selection_rules.runs({"a.json": rows})
  assert name == "a.json finetune 5 demos seed 0" and [r["step"] for r in group] == [1, 2, 3]
  summary = {s["rule"]: s for s in selection_rules.summarise([(name, group)], margin=0.02)}
  # The checkpoints' successes (0.1, 0.3, 0.2) tell which one each rule picked.
  assert {rule: s["picked_success"] for rule, s in summary.items()} == pytest.approx(
      {"spearman": 0.2, "spearman_early": 0.1, "return_pearson": 0.3, "actor_spearman": 0.3,
       "heldout_mse": 0.3, "last": 0.2})
  without_curves = {s["rule"]: s for s in selection_rules.summarise(
      [(name, group[:1] + [row(0, 4, 0.5, 0.1, 0.2)])], margin=0.02)}
  assert without_curves["return_pearson"]["runs"] == 0  # a row written without the curves
  assert without_curves["return_pearson"]["picked_success"] is None
  assert without_curves["spearman"]["runs"] == 1
  assert summary["last"]["random_success"] == pytest.approx(0.2)
  assert summary["last"]["best_success"] == pytest.approx(0.3)
  assert summary["last"]["mean_rho_value_success"] == pytest.approx(0.5)
  assert selection_rules.pearson([1, 2, 3], [2, 4, 6]) == pytest.approx(1.0)
  assert selection_rules.pearson([1, 1, 1], [2, 4, 6]) == 0.0


def test_state_probe_agent_override_sets_the_cql_config():
  from absl import flags
  from absl.testing import flagsaver

  from experiments.probes import state_bc

  rng = np.random.default_rng(0)
  data = state_bc.transitions([rng.normal(size=(6, 3)).astype(np.float32)], [_demo_labels(6)],
                              [np.array([1.0], np.float32)])
  if not flags.FLAGS.is_parsed():
    flags.FLAGS.mark_as_parsed()
  measured = []
  with flagsaver.flagsaver(learner="cql", hidden=["8"], batch_size=8, checkpoints=2,
                           agent_override=["optim.policy_lr=0.0", "cql.actor_bc_weight=2.5"]):
    state_bc.fit([([data], [1.0], 4)], 0,
                 lambda agent, step: measured.append((agent.config, agent.act(data.features,
                                                                              data.tasks))))
  (config, first), (_, last) = measured
  assert (config.optim.policy_lr, config.cql.actor_bc_weight) == (0.0, 2.5)
  np.testing.assert_array_equal(first, last)  # a zero policy lr leaves the actor where it was


def test_action_scale_measures_a_shrunken_policy():
  from experiments.probes import action_scale

  rng = np.random.default_rng(0)
  labels = rng.uniform(-0.5, 0.5, (400, 7))
  stats = action_scale.scale_stats(0.7 * labels, labels)
  np.testing.assert_allclose(stats["ratio"], 0.7, rtol=1e-6)
  np.testing.assert_allclose(stats["slopes"], 0.7, atol=1e-3)
  assert action_scale.scale_stats(labels, labels)["ratio"] == pytest.approx(1.0)
  # Scaling multiplies delta xyz only, within the bounds.
  out = action_scale.scaled(np.array([[0.5, -0.8, 0.1, 0.2, 0.2, 0.2, 1.0]]), 1.5)
  np.testing.assert_allclose(out, [[0.75, -1.0, 0.15, 0.2, 0.2, 0.2, 1.0]], rtol=1e-6)
  with pytest.raises(ValueError, match="one shape"):
    action_scale.scale_stats(labels, labels[:, :2])


def test_failure_states_counts_failures_per_initial_state():
  from experiments.probes import failure_states

  def run(*outcomes):  # (success, success_step) per episode
    return {"episodes": [{"success": s, "success_step": t} for s, t in outcomes]}

  records = [run((True, 20), (False, -1), (True, 50)), run((True, 39), (True, 41), (False, -1))]
  # A success after the limit counts as a failure.
  assert failure_states.failure_counts(records, 40).tolist() == [0, 2, 2]
  assert failure_states.failure_counts(records, 60).tolist() == [0, 1, 1]
  with pytest.raises(ValueError, match="different numbers of episodes"):
    failure_states.failure_counts([records[0], run((True, 3))], 40)
  r = failure_states.correlations(np.array([0, 1, 2]), {"up": np.array([1.0, 2.0, 3.0]),
                                                        "flat": np.ones(3)})
  assert r["up"] == pytest.approx(1.0) and np.isnan(r["flat"])
