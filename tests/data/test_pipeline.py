"""The tf.data pipeline: the same labels and frames as the in-memory path, filtering, resuming."""

import numpy as np
import pytest

from tests.data.toy_bridge import DATASET_NAME, IMAGE_SIZE
from ptr_jax.data import (EpisodeFilter, InMemoryDataset, PipelineConfig, RldsTransitionSource,
                          TaskVocabulary, TransitionConfig, select_episodes)

CONFIG = TransitionConfig(image_size=16, reward_steps=3, reward_scale=11.0, reward_shift=-1.0)


@pytest.fixture(scope="module")
def vocab(bridge_index):
  return TaskVocabulary.build(bridge_index.report.tasks, num_placeholders=1)


@pytest.fixture(scope="module")
def memory(bridge_data_dir, vocab):
  return InMemoryDataset.from_rlds(bridge_data_dir, DATASET_NAME, vocab=vocab, config=CONFIG,
                                   stored_image_size=IMAGE_SIZE)


def _source(bridge_index, vocab, episode_filter=EpisodeFilter(), **pipeline):
  pipeline = PipelineConfig(**{"batch_size": 16, "shuffle_buffer": 64, "deterministic": True,
                               "num_threads": 2, **pipeline})
  records = select_episodes(bridge_index.records, episode_filter)
  return RldsTransitionSource(bridge_index, records, vocab, CONFIG, pipeline)


def _memory_rows(memory, batch):
  """The in-memory row of each batch row, found from the state's (episode_id, step) code."""
  positions = {int(key.rsplit("#", 1)[1]): p for p, key in enumerate(memory.episode_keys)}
  return np.array([memory.episode_starts[positions[int(episode)]] + int(step)
                   for episode, step in batch.states[:, :2]])


def test_batches_have_the_batch_type(bridge_index, vocab):
  batch = _source(bridge_index, vocab).sample(16)
  assert batch.images.shape == batch.next_images.shape == (16, 16, 16, 3)
  assert batch.images.dtype == batch.next_images.dtype == np.uint8
  assert batch.states.shape == batch.next_states.shape == (16, 7)
  assert batch.actions.shape == (16, 7) and batch.actions.dtype == np.float32
  assert batch.rewards.shape == batch.masks.shape == (16,)
  assert batch.tasks.shape == (16, vocab.size)
  np.testing.assert_array_equal(batch.tasks.sum(axis=1), 1)


def test_same_labels_and_frames_as_in_memory(bridge_index, vocab, memory):
  source = _source(bridge_index, vocab)
  seen = set()
  for _ in range(8):
    batch = source.sample(16)
    rows = _memory_rows(memory, batch)
    expected = memory.rows(rows)
    for field in ("states", "rewards", "masks", "next_states", "tasks", "images", "next_images"):
      np.testing.assert_array_equal(getattr(batch, field), getattr(expected, field), err_msg=field)
    np.testing.assert_allclose(batch.actions, expected.actions, atol=1e-6)
    seen.update(rows.tolist())
  assert len(seen) > memory.num_transitions // 2, "the pipeline should cover most transitions"


def test_in_memory_from_rlds_matches_from_episodes(memory, episodes, vocab):
  in_index_order = sorted(episodes, key=lambda e: (e.file_path.split("/")[-2], e.episode_id))
  direct = InMemoryDataset.from_episodes(in_index_order, vocab=vocab, config=CONFIG)
  assert direct.episode_keys == memory.episode_keys
  for field in ("states", "actions", "rewards", "masks", "next_rows", "task_ids", "episode_starts"):
    np.testing.assert_array_equal(getattr(direct, field), getattr(memory, field), err_msg=field)
  # The RLDS frames went through JPEG; the direct ones did not.
  assert np.abs(direct.images.astype(int) - memory.images.astype(int)).mean() < 3


def test_final_step_rule_in_the_pipeline(bridge_index, vocab, memory):
  source = _source(bridge_index, vocab, batch_size=64)
  lengths = {record.episode_id: record.length for record in bridge_index.records}
  finals = 0
  for _ in range(4):
    batch = source.sample(64)
    episode_ids, steps = batch.states[:, 0].astype(int), batch.states[:, 1].astype(int)
    remaining = np.array([lengths[e] for e in episode_ids]) - steps
    np.testing.assert_array_equal(batch.rewards, np.where(remaining <= 3, 10.0, -1.0))
    np.testing.assert_array_equal(batch.masks, np.where(remaining <= 3, 0.0, 1.0))
    final = remaining == 1
    finals += final.sum()
    np.testing.assert_array_equal(batch.next_states[final], batch.states[final])
    np.testing.assert_array_equal(batch.next_images[final], batch.images[final])
    np.testing.assert_array_equal(batch.next_states[~final, 1], steps[~final] + 1)
  assert finals > 0


def test_truncated_episodes_through_both_loaders(tmp_path):
  """An episode without is_last: no reward, no terminal step, in tf.data and in memory alike;
  drop_truncated leaves it out before any frame is decoded."""
  from tests.data.toy_bridge import make_episode
  from ptr_jax.data import load_index, write_rlds_dataset
  episodes = [make_episode(0, "bridge_data_v2", "toykitchen1", "pick_cube", "pick", 5),
              make_episode(1, "bridge_data_v2", "toykitchen1", "pick_cube", "pick", 4,
                           truncated=True)]
  write_rlds_dataset(episodes, str(tmp_path), "cut", image_size=IMAGE_SIZE)
  index = load_index(str(tmp_path), "cut", image_size=IMAGE_SIZE)
  vocab = TaskVocabulary(("pick",))
  source = RldsTransitionSource(index, index.records, vocab, CONFIG, PipelineConfig(
      batch_size=9, shuffle_buffer=9, deterministic=True, num_threads=1))
  batch = source.sample(36)
  episode_ids, steps = batch.states[:, 0].astype(int), batch.states[:, 1].astype(int)
  assert set(zip(episode_ids, steps)) == {(0, t) for t in range(5)} | {(1, t) for t in range(4)}
  complete = episode_ids == 0
  np.testing.assert_array_equal(batch.rewards[~complete], -1.0)
  np.testing.assert_array_equal(batch.masks[~complete], 1.0)
  np.testing.assert_array_equal(batch.rewards[complete], np.where(steps[complete] >= 2, 10., -1.))
  memory = InMemoryDataset.from_rlds(str(tmp_path), "cut", vocab=vocab, config=CONFIG,
                                     stored_image_size=IMAGE_SIZE)
  np.testing.assert_array_equal(memory.rewards, [-1, -1, 10, 10, 10, -1, -1, -1, -1])
  np.testing.assert_array_equal(memory.masks, [1, 1, 0, 0, 0, 1, 1, 1, 1])
  kept = InMemoryDataset.from_rlds(str(tmp_path), "cut", vocab=vocab, config=CONFIG,
                                   stored_image_size=IMAGE_SIZE,
                                   episode_filter=EpisodeFilter(drop_truncated=True))
  assert kept.episode_keys == (index.records[0].key,)


def test_held_out_scene_never_streamed(bridge_index, vocab):
  source = _source(bridge_index, vocab, EpisodeFilter(exclude_scenes=("toykitchen6",)))
  episode_ids = set()
  for _ in range(6):
    episode_ids.update(source.sample(16).states[:, 0].astype(int).tolist())
  assert episode_ids == {3, 4, 5, 6, 7, 9}


def test_uneven_sample_sizes_and_deterministic_mode(bridge_index, vocab):
  first, second = _source(bridge_index, vocab), _source(bridge_index, vocab)
  sizes = [5, 16, 30, 1]
  for size in sizes:
    a, b = first.sample(size), second.sample(size)
    assert a.rewards.shape == (size,)
    np.testing.assert_array_equal(a.states, b.states)
  whole = _source(bridge_index, vocab)
  stream = np.concatenate([whole.sample(16).states for _ in range(4)])
  replay = _source(bridge_index, vocab)
  pieces = np.concatenate([replay.sample(size).states for size in sizes])
  np.testing.assert_array_equal(pieces, stream[:sum(sizes)])


def test_restored_source_is_deterministic(bridge_index, vocab):
  source = _source(bridge_index, vocab, deterministic=False, seed=3)
  source.sample(16)
  state = source.get_state()
  assert state == {"seed": 3, "restarts": 0, "rows_drawn": 16}
  resumed = [_source(bridge_index, vocab, deterministic=True, seed=3) for _ in range(2)]
  for restored in resumed:
    restored.set_state(state)
  np.testing.assert_array_equal(resumed[0].sample(16).states, resumed[1].sample(16).states)
  assert resumed[0].get_state()["restarts"] == 1
  with pytest.raises(ValueError, match="seed"):
    resumed[0].set_state({**state, "seed": 4})


def test_empty_selection_is_an_error(bridge_index, vocab):
  with pytest.raises(ValueError, match="no episodes selected"):
    _source(bridge_index, vocab, EpisodeFilter(scenes=("no_such_scene",)))


def test_streamed_prior_trains_and_resumes_from_the_bridge_config(bridge_data_dir, tmp_path):
  """The full-scale bridge path: data.stream_prior through experiment_data, train and resume."""
  from experiments.configs import ptr_bridge
  from ptr_jax import checkpoints, train, training_data, workdirs
  from tests import conftest
  config = ptr_bridge.get_config("ptr,smoke")  # pnp_heldout_toykitchen6: no toykitchen6 prior
  config.agent = conftest.tiny_cql_config()
  dataset = f"{bridge_data_dir}/{DATASET_NAME}"
  config.data.update(prior_path=dataset, target_path=dataset, heldout_fraction=0.0,
                     stream_prior=True, stored_image_size=IMAGE_SIZE,
                     image_size=conftest.IMAGE_SIZE, shuffle_buffer=64, num_threads=2)
  config.data.target_filter = dict(scenes=("toykitchen6",), tasks=("put the spoon in the pot",))
  # 2 prior tasks + 6 reserved slots: the task one-hot of test_end_to_end_rlds's run (8 wide),
  # whose host-placement dispatch (same agent, batch and frames) this run then reuses, compiled.
  config.data.num_placeholders = 6
  for phase_config in (config.pretrain, config.finetune):
    phase_config.update(num_steps=2, batch_size=8, log_every=1, checkpoint_every=1)
  workdir = str(tmp_path / "run")

  def run(phase: str) -> train.TrainResult:
    data, _ = training_data.experiment_data(config, phase)  # a restarted command's fresh sources
    assert isinstance(data.prior, RldsTransitionSource)
    return train.train(config, workdirs.phase_workdir(workdir, phase), data=data, phase=phase,
                       init_workdir=workdirs.phase_workdir(workdir, "pretrain"), progress=False)

  assert run("pretrain").step == 2
  config.pretrain.num_steps = 3
  assert run("pretrain").step == 3  # resumed: a fresh shuffle of the prior, the state exact
  _, _, data_state = checkpoints.restore(workdirs.phase_workdir(workdir, "pretrain"))
  assert data_state["prior"]["restarts"] == 1 and data_state["prior"]["rows_drawn"] == 3 * 8
  assert run("finetune").step == 5
  _, _, data_state = checkpoints.restore(workdirs.phase_workdir(workdir, "finetune"))
  # floor(8 * 0.9) = 7 prior rows per fine-tuning step, the rest from the in-memory target.
  assert data_state["prior"]["rows_drawn"] == 2 * 7 and data_state["target"] is not None
