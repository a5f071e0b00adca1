"""Exact prior/target mixing, the tau schedule, metrics, and exact resuming."""

import json

import numpy as np
import pytest

from tests.data.toy_bridge import make_episode
from ptr_jax.data import (BatchMixer, InMemoryDataset, MixingSchedule, TaskVocabulary,
                          TransitionConfig)

CONFIG = TransitionConfig(image_size=8)


@pytest.fixture(scope="module")
def vocab():
  return TaskVocabulary.build(["pick cube", "open drawer"], num_placeholders=1).bind_placeholder(
      "sort bins")


@pytest.fixture(scope="module")
def prior(vocab):
  episodes = [make_episode(i, "sim", "kitchen", "t", "pick cube" if i % 2 else "open drawer", 6,
                           image_size=8) for i in range(4)]
  return InMemoryDataset.from_episodes(episodes, vocab=vocab, config=CONFIG)


@pytest.fixture(scope="module")
def target(vocab):
  episodes = [make_episode(100 + i, "sim", "kitchen", "t", "sort bins", 8, image_size=8)
              for i in range(2)]
  return InMemoryDataset.from_episodes(episodes, vocab=vocab, config=CONFIG)


@pytest.mark.parametrize("batch_size, tau, prior_count", [
    (256, 0.9, 230), (64, 0.7, 44), (100, 0.29, 29), (10, 0.3, 3), (8, 1.0, 8), (8, 0.0, 0),
    (7, 0.8, 5)])
def test_exact_counts(prior, target, vocab, batch_size, tau, prior_count):
  mixer = BatchMixer(prior.sampler(0), target.sampler(1), MixingSchedule.joint(tau), batch_size,
                     vocab)
  batch, metrics = mixer.next()
  assert batch.rewards.shape == (batch_size,)
  from_target = batch.tasks.argmax(axis=1) == vocab.id("sort bins")
  assert not from_target[:prior_count].any() and from_target[prior_count:].all()
  assert metrics["data/prior_count"] == prior_count
  assert metrics["data/target_count"] == batch_size - prior_count
  assert metrics["data/prior_fraction"] == prior_count / batch_size
  assert metrics["data/tau"] == tau


def test_schedule_phases():
  finetune = MixingSchedule.finetuning(tau=0.5, start_step=3)
  assert [finetune.prior_count(step, 10) for step in range(5)] == [10, 10, 10, 5, 5]
  assert MixingSchedule.pretraining().prior_count(0, 10) == 10
  assert MixingSchedule.joint(0.9).prior_count(0, 64) == 57
  with pytest.raises(ValueError, match="tau"):
    MixingSchedule(tau=1.5)


def test_pretraining_needs_no_target(prior, vocab):
  mixer = BatchMixer(prior.sampler(0), None, MixingSchedule.pretraining(), 16, vocab)
  batch, metrics = mixer.next()
  assert metrics["data/target_count"] == 0 and batch.rewards.shape == (16,)
  finetuning = BatchMixer(prior.sampler(0), None, MixingSchedule.finetuning(0.9, start_step=1),
                          16, vocab)
  finetuning.next()
  with pytest.raises(ValueError, match="step 1 needs 2 target rows"):
    finetuning.next()


def test_per_task_count_metrics(prior, target, vocab):
  mixer = BatchMixer(prior.sampler(0), target.sampler(1), MixingSchedule.joint(0.75), 32, vocab)
  batch, metrics = mixer.next()
  task_counts = {key: value for key, value in metrics.items() if key.startswith("data/task_count/")}
  assert task_counts["data/task_count/sort bins"] == 8
  assert sum(task_counts.values()) == 32
  expected = np.bincount(batch.tasks.argmax(axis=1), minlength=vocab.size)
  for task_id, name in enumerate(vocab.names):
    assert metrics.get(f"data/task_count/{name}", 0) == expected[task_id]
  assert all(key.startswith("data/") for key in metrics)
  assert all(isinstance(value, (int, float)) for value in metrics.values())


def test_resume_exactly(prior, target, vocab):
  def mixer():
    return BatchMixer(prior.sampler(0), target.sampler(1), MixingSchedule.finetuning(0.5, 2), 12,
                      vocab)

  original = mixer()
  for _ in range(3):
    original.next()
  state = json.loads(json.dumps(original.get_state()))
  expected = [original.next()[0] for _ in range(2)]
  restored = mixer()
  restored.set_state(state)
  assert restored.step == 3
  for batch in expected:
    np.testing.assert_array_equal(restored.next()[0].states, batch.states)
  with pytest.raises(ValueError,
                     match="checkpoint has a target source state but this mixer lacks one"):
    BatchMixer(prior.sampler(0), None, MixingSchedule.pretraining(), 12, vocab).set_state(state)
