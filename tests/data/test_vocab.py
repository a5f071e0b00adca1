"""The task vocabulary: ids, reserved placeholder slots, aliases, saving."""

import json

import numpy as np
import pytest

from ptr_jax.data import TaskVocabulary


@pytest.fixture
def vocab():
  return TaskVocabulary.build(["put spoon in pot", "open drawer", "open drawer"],
                              num_placeholders=2)


def test_ids_are_sorted_tasks_then_placeholders(vocab):
  assert vocab.size == 4
  assert vocab.id("open drawer") == 0 and vocab.id("put spoon in pot") == 1
  assert vocab.free_placeholders == ("<placeholder_0>", "<placeholder_1>")
  np.testing.assert_array_equal(vocab.ids(["put spoon in pot", "open drawer"]), [1, 0])


def test_one_hot(vocab):
  one_hot = vocab.one_hot(np.array([1, 3]))
  assert one_hot.shape == (2, 4) and one_hot.dtype == np.float32
  np.testing.assert_array_equal(one_hot, [[0, 1, 0, 0], [0, 0, 0, 1]])
  with pytest.raises(ValueError, match="task ids"):
    vocab.one_hot(np.array([4]))


def test_unknown_task_error_names_the_options(vocab):
  with pytest.raises(ValueError, match="unknown task 'sort bins'.*bind_placeholder"):
    vocab.id("sort bins")


def test_bind_placeholder_keeps_trained_ids(vocab):
  bound = vocab.bind_placeholder("sort bins")
  assert bound.id("sort bins") == 2
  assert bound.id("open drawer") == 0 and bound.size == vocab.size
  assert bound.free_placeholders == ("<placeholder_1>",)
  second = bound.bind_placeholder("stack cups", slot="<placeholder_1>")
  assert second.id("stack cups") == 3
  with pytest.raises(ValueError, match="no free reserved slot"):
    second.bind_placeholder("third task")
  with pytest.raises(ValueError, match="already has id"):
    bound.bind_placeholder("open drawer")
  bound.check_compatible(vocab)  # binding only fills placeholders


def test_alias_retargets_existing_id(vocab):
  aliased = vocab.with_alias("put spoon in new bowl", "put spoon in pot")
  assert aliased.id("put spoon in new bowl") == aliased.id("put spoon in pot") == 1
  assert aliased.size == vocab.size
  assert "put spoon in new bowl" in aliased and "put spoon in new bowl" not in vocab
  with pytest.raises(ValueError, match="unknown task"):
    vocab.with_alias("x", "not a task")


def test_dict_round_trip_through_json(vocab):
  saved = vocab.bind_placeholder("sort bins").with_alias("open the drawer", "open drawer")
  restored = TaskVocabulary.from_dict(json.loads(json.dumps(saved.to_dict())))
  assert restored == saved
  assert restored.id("open the drawer") == 0 and restored.id("sort bins") == 2


def test_check_compatible_refuses_moved_ids(vocab):
  other = TaskVocabulary(("put spoon in pot", "open drawer", "<placeholder_0>", "<placeholder_1>"))
  with pytest.raises(ValueError, match="mismatch at id 0"):
    other.check_compatible(vocab)
  with pytest.raises(ValueError, match="1 slots here, 4 in the checkpoint"):
    TaskVocabulary.build(["open drawer"]).check_compatible(vocab)


def test_invalid_vocabularies():
  with pytest.raises(ValueError, match="duplicate"):
    TaskVocabulary(("a", "a"))
  with pytest.raises(ValueError, match="points to unknown task"):
    TaskVocabulary(("a",), {"b": "c"})
  with pytest.raises(ValueError, match="expected keys"):
    TaskVocabulary.from_dict({"names": ["a"]})
