"""Checkpoints: exact round trips, atomicity, retention, refusal of incompatible runs, damaged
checkpoints and full disks."""

import logging
import os
import shutil

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
import pytest

from ptr_jax import checkpoints, compatibility, resume
from ptr_jax.policy import load_policy
from ptr_jax.agents import configs as agent_configs
from ptr_jax.agents import cql
from ptr_jax.data import TaskVocabulary, resize_frames
from ptr_jax.types import ActionBounds
from tests.conftest import IMAGE_SIZE, tiny_cql_config, truncate_arrays

VOCAB = TaskVocabulary.build(["open the drawer", "put the spoon in the pot"], num_placeholders=1)
# A numpy PCG64 state holds 128-bit integers; JSON must carry them exactly.
DATA_STATE = {"step": 7, "prior": {"bit_generator": {"state": {"state": 2**127 + 12345,
                                                               "inc": 2**100 + 1}}},
              "target": None}


def leaves_equal(left, right) -> bool:
  def as_numpy(leaf):
    if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
      leaf = jax.random.key_data(leaf)
    return np.asarray(leaf)
  pairs = zip(jax.tree.leaves(left), jax.tree.leaves(right))
  return (jax.tree.structure(left) == jax.tree.structure(right)
          and all(np.array_equal(as_numpy(a), as_numpy(b)) for a, b in pairs))


@pytest.fixture(scope="module")
def config():
  return tiny_cql_config()


@pytest.fixture(scope="module")
def state(config):
  batch = checkpoints.example_batch(config, vocab_size=VOCAB.size, image_size=IMAGE_SIZE)
  return cql.create(config, jax.random.key(0), batch)


@pytest.fixture(scope="module")
def metadata(config):
  return {"agent_config": compatibility.config_to_json(config), "vocab": VOCAB.to_dict(),
          "action_bounds": compatibility.action_bounds_to_json(ActionBounds()),
          "image_size": IMAGE_SIZE, "dataset_fingerprint": {"prior": "abc"}}


def test_round_trip_restores_every_leaf_with_and_without_template(tmp_path, state, metadata):
  path = checkpoints.save(tmp_path, state, step=3, metadata=metadata, data_state=DATA_STATE)
  assert os.path.isdir(path) and checkpoints.latest_step(tmp_path) == 3

  restored, restored_metadata, data_state = checkpoints.restore(tmp_path, state)
  assert leaves_equal(restored, state)
  assert data_state == DATA_STATE
  assert restored_metadata["step"] == 3 and restored_metadata["vocab"] == VOCAB.to_dict()

  # A notebook restores with no template at all: the metadata rebuilds the structure.
  from_metadata, _, _ = checkpoints.restore(tmp_path)
  assert leaves_equal(from_metadata, state)

  sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  sharded, _, _ = checkpoints.restore(tmp_path, state, shardings=jax.tree.map(lambda _: sharding,
                                                                              state))
  assert all(leaf.sharding == sharding for leaf in jax.tree.leaves(sharded))


def test_interrupted_save_keeps_the_last_complete_checkpoint(tmp_path, state, metadata):
  checkpoints.save(tmp_path, state, step=2, metadata=metadata, data_state=None)
  # What a run killed while writing step 4 leaves behind: orbax's uncommitted temporary dir.
  partial = os.path.join(checkpoints.checkpoint_dir(tmp_path), "4.orbax-checkpoint-tmp-1797")
  shutil.copytree(os.path.join(checkpoints.checkpoint_dir(tmp_path), "2", "metadata"),
                  os.path.join(partial, "metadata"))
  assert checkpoints.latest_step(tmp_path) == 2
  restored, _, data_state = checkpoints.restore(tmp_path, state)
  assert leaves_equal(restored, state) and data_state is None
  checkpoints.save(tmp_path, state, step=4, metadata=metadata, data_state=None)
  assert checkpoints.all_steps(tmp_path) == [2, 4]


def test_retention_and_argument_errors(tmp_path, state, metadata):
  for step in (1, 2, 3):
    checkpoints.save(tmp_path, state, step=step, metadata=metadata, data_state=None)
  assert checkpoints.all_steps(tmp_path) == [1, 2, 3]  # saving deletes nothing
  checkpoints.prune(tmp_path, None)
  assert checkpoints.all_steps(tmp_path) == [1, 2, 3]
  checkpoints.prune(tmp_path, 2)
  assert checkpoints.all_steps(tmp_path) == [2, 3]
  # An interim checkpoint (a run stopped off its cadence) stays the latest until a regular one
  # follows it; then it goes, whatever max_to_keep.
  checkpoints.save(tmp_path, state, step=4, metadata=metadata, data_state=None, interim=True)
  checkpoints.prune(tmp_path, None)
  assert checkpoints.all_steps(tmp_path) == [2, 3, 4] and checkpoints.interim_steps(tmp_path) == [4]
  assert checkpoints.latest_step(tmp_path) == 4  # orbax ignores the interim list
  checkpoints.save(tmp_path, state, step=6, metadata=metadata, data_state=None)
  checkpoints.prune(tmp_path, None)
  assert checkpoints.all_steps(tmp_path) == [2, 3, 6] and checkpoints.interim_steps(tmp_path) == []
  with pytest.raises(ValueError, match="step 3 already exists"):
    checkpoints.save(tmp_path, state, step=3, metadata=metadata, data_state=None)
  with pytest.raises(ValueError, match=r"metadata lacks \['vocab'\]"):
    checkpoints.save(tmp_path, state, step=5, data_state=None,
                     metadata={key: value for key, value in metadata.items() if key != "vocab"})
  with pytest.raises(FileNotFoundError, match="no checkpoint at step 9"):
    checkpoints.restore(tmp_path, state, step=9)
  assert checkpoints.latest_step(tmp_path / "elsewhere") is None


def test_check_compatible_names_the_mismatch(config, metadata):
  stored = {**metadata, "step": 10}
  bound = VOCAB.bind_placeholder("sort the bins")  # binding a reserved slot is allowed
  compatibility.check_compatible(stored, config, bound, action_bounds=ActionBounds(),
                               image_size=IMAGE_SIZE, dataset_fingerprint={"prior": "abc"})

  wider = tiny_cql_config(**{"critic.hidden_dims": (32, 64)})
  with pytest.raises(ValueError, match=r"agent\.critic\.hidden_dims: \[32, 64\] here, \[32, 32\]"):
    compatibility.check_compatible(stored, wider, VOCAB)
  with pytest.raises(ValueError, match=r"agent\.cql\.alpha"):
    compatibility.check_compatible(stored, tiny_cql_config(**{"cql.alpha": 1.0}), VOCAB)

  renamed = TaskVocabulary.build(["close the drawer", "put the spoon in the pot"],
                                 num_placeholders=1)
  with pytest.raises(ValueError, match="task vocabulary mismatch at id 0: 'close the drawer'"):
    compatibility.check_compatible(stored, config, renamed)
  with pytest.raises(ValueError, match="task vocabulary mismatch: 2 slots here, 3"):
    compatibility.check_compatible(stored, config, TaskVocabulary.build(["a", "b"]))
  with pytest.raises(ValueError, match="task vocabulary mismatch with checkpoint step 10"):
    compatibility.check_compatible(stored, config, bound, exact_vocab=True)

  with pytest.raises(ValueError, match="image_size mismatch .*: 64 here, 16"):
    compatibility.check_compatible(stored, config, VOCAB, image_size=64)
  narrow = ActionBounds(low=(-0.02,) * 3 + (-0.25,) * 3 + (0.0,), high=(0.02,) * 3 + (0.25,) * 3
                        + (1.0,))
  with pytest.raises(ValueError, match="action_bounds mismatch"):
    compatibility.check_compatible(stored, config, VOCAB, action_bounds=narrow)
  with pytest.raises(ValueError, match="dataset_fingerprint mismatch .*prior data is xyz here"):
    compatibility.check_compatible(stored, config, VOCAB, dataset_fingerprint={"prior": "xyz"})


def test_a_checkpoint_from_before_a_config_field_existed_reads_it_at_its_default(
    tmp_path, config, state, metadata):
  """A field the library added later (here cql.actor_bc_weight) is absent from older
  checkpoints: they count as its default, and restore and load_policy fill it in."""
  older = {**metadata, "agent_config": compatibility.config_to_json(config)}
  del older["agent_config"]["cql"]["actor_bc_weight"]
  compatibility.check_compatible(older, config, VOCAB)
  with pytest.raises(ValueError, match=r"agent\.cql\.actor_bc_weight: 1\.0 here, 0\.0"):
    compatibility.check_compatible(older, tiny_cql_config(**{"cql.actor_bc_weight": 1.0}), VOCAB)
  checkpoints.save(tmp_path, state, step=1, metadata=older, data_state=None)
  assert load_policy(str(tmp_path)).agent_config.cql.actor_bc_weight == 0.0
  assert leaves_equal(checkpoints.restore(tmp_path)[0], state)
  # Stored values win over the defaults, at every depth.
  assert compatibility.stored_agent_config(older).critic.hidden_dims == (32, 32)
  # Resuming such a run: the experiment config's copy of the agent lacks the field too.
  experiment = ml_collections.ConfigDict(dict(seed=0, agent=config, pretrain=dict(num_steps=4)))
  run = {**older, "config": compatibility.config_to_json(experiment)}
  del run["config"]["agent"]["cql"]["actor_bc_weight"]
  compatibility.check_compatible(run, config, VOCAB, experiment_config=experiment,
                               experiment_ignore=resume.resume_ignore(experiment, "pretrain"))


def test_a_checkpoint_from_before_an_option_was_removed_resumes_if_it_was_off(config, metadata):
  """Checkpoints store the removed learner options at their off values: dropped, they fit the
  current config; one trained with such an option on is refused by name."""
  stored = compatibility.config_to_json(config)
  stored["cql"].update(uniform_gripper_samples=False, gripper_choice_weight=0.0,
                       actor_on_critic_embedding=False)
  with pytest.raises(ValueError, match="gripper_choice_weight"):
    compatibility.check_compatible({**metadata, "agent_config": stored}, config, VOCAB)
  current = agent_configs.without_removed_options(stored)
  compatibility.check_compatible({**metadata, "agent_config": current}, config, VOCAB)
  assert "gripper_choice_weight" in stored["cql"]  # the stored record is left as it was
  bc = {"kind": "bc", "awbc": {"agent": stored}}
  assert agent_configs.without_removed_options(bc)["awbc"]["agent"] == current
  stored["cql"]["gripper_choice_weight"] = 1.0
  with pytest.raises(ValueError, match=r"cql\.gripper_choice_weight=1\.0"):
    agent_configs.without_removed_options(stored)


def test_config_json_round_trip_keeps_tuples(config):
  restored = compatibility.config_from_json(compatibility.config_to_json(config))
  assert restored.critic.hidden_dims == (32, 32)
  assert isinstance(restored.encoder.stage_strides, tuple)
  assert compatibility.config_differences(compatibility.config_to_json(restored),
                                        compatibility.config_to_json(config)) == []


def test_load_policy_maps_raw_observations_to_raw_actions(tmp_path, config, state, metadata):
  checkpoints.save(tmp_path, state, step=1, metadata=metadata, data_state=None)
  policy = load_policy(str(tmp_path))
  assert policy.step == 1 and policy.vocab == VOCAB and policy.image_size == IMAGE_SIZE
  images = np.random.default_rng(0).integers(0, 256, (2, 2 * IMAGE_SIZE, 2 * IMAGE_SIZE, 3),
                                              dtype=np.uint8)  # resized to the trained size
  states = np.zeros((2, 7), np.float32)
  actions = policy(images, states, "open the drawer")
  bounds = ActionBounds()
  assert actions.shape == (2, 7)
  assert (actions >= np.asarray(bounds.low)).all() and (actions <= np.asarray(bounds.high)).all()
  expected = cql.sample_actions(state, resize_frames(images, IMAGE_SIZE), states,
                                VOCAB.one_hot(VOCAB.ids(["open the drawer"] * 2)), config=config)
  np.testing.assert_allclose(actions, bounds.unnormalize(np.asarray(expected)), atol=1e-6)
  with pytest.raises(ValueError, match="unknown task 'sort the bins'"):
    policy(images, states, "sort the bins")


def test_a_damaged_checkpoint_is_reported_as_damaged_not_as_a_mismatch(tmp_path, state, metadata):
  for step in (2, 4):
    checkpoints.save(tmp_path, state, step=step, metadata=metadata, data_state=None)
  directory = checkpoints.checkpoint_dir(tmp_path)
  truncate_arrays(os.path.join(directory, "4"))
  with pytest.raises(checkpoints.DamagedCheckpointError,
                     match=r"checkpoint 4 in .*checkpoints is damaged: its files cannot be read"):
    checkpoints.restore(tmp_path, state, step=4)
  with open(os.path.join(directory, "2", "metadata", "metadata"), "r+b") as file:
    file.truncate(20)  # the JSON metadata cut short
  with pytest.raises(checkpoints.DamagedCheckpointError, match=r"checkpoint 2 .*\(JSONDecodeError"):
    checkpoints.restore_metadata(tmp_path, 2)

  # A state of another config is still a mismatch, naming the arrays, not damage.
  checkpoints.save(tmp_path, state, step=6, metadata=metadata, data_state=None)
  other = checkpoints.abstract_state(tiny_cql_config(**{"critic.hidden_dims": (32, 16)}),
                                     vocab_size=VOCAB.size, image_size=IMAGE_SIZE)
  with pytest.raises(ValueError, match=r"does not match the state template .*: 12 array\(s\) "
                                       r"differ: params\.critic\.critic_head\.dense1\.bias: shape "
                                       r"\(2, 16\) here, \(2, 32\) in the checkpoint"):
    checkpoints.restore(tmp_path, other, step=6)

  assert checkpoints.move_aside(tmp_path, 4) == os.path.join(directory, "damaged_4")
  assert checkpoints.all_steps(tmp_path) == [2, 6]  # orbax no longer lists it
  assert os.path.isdir(os.path.join(directory, "damaged_4"))


def test_save_refuses_a_checkpoint_the_disk_has_no_room_for(tmp_path, state, metadata,
                                                              monkeypatch):
  checkpoints.save(tmp_path, state, step=2, metadata=metadata, data_state=None)
  real_usage = shutil.disk_usage
  monkeypatch.setattr(shutil, "disk_usage",
                      lambda path: real_usage(path)._replace(free=1000))
  with pytest.raises(checkpoints.CheckpointSpaceError,
                     match=r"out of disk space: checkpoint 4 needs about [0-9.]+ MiB in "
                           r".*checkpoints, where 1000 bytes are free\. .* re-run the same "
                           r"command: it resumes from checkpoint 2"):
    checkpoints.save(tmp_path, state, step=4, metadata=metadata, data_state=None)
  assert os.listdir(checkpoints.checkpoint_dir(tmp_path)) == ["2"]  # nothing was written


def test_a_disk_that_fills_during_a_save_is_reported_once(tmp_path, state, metadata, monkeypatch,
                                                          caplog):
  """What orbax does when the disk fills mid-save (seen on a 4 MiB tmpfs): each of its threads
  logs the tensorstore error, then the save raises it as a ValueError, leaving its temporary
  directory behind."""
  checkpoints.save(tmp_path, state, step=2, metadata=metadata, data_state=None)
  tensorstore_error = ('RESOURCE_EXHAUSTED: Error writing "params.critic.kernel/0.0" in OCDBT '
                       'database: Failed to write 251987 bytes to file 19: No space left on '
                       "device [os_error_code='28']")

  def full_disk_save(manager, step, args):
    del args
    os.makedirs(os.path.join(str(manager.directory), f"{step}.orbax-checkpoint-tmp", "state"))
    for thread in ("array_type_handler", "write_metadata_after_commits"):
      logging.getLogger("absl").error("[thread=%s] raised an exception: %s", thread,
                                      tensorstore_error)
    raise ValueError(tensorstore_error)

  monkeypatch.setattr(ocp.CheckpointManager, "save", full_disk_save)
  with caplog.at_level(logging.ERROR), pytest.raises(
      checkpoints.CheckpointSpaceError, match="out of disk space: checkpoint 4 needs about"):
    checkpoints.save(tmp_path, state, step=4, metadata=metadata, data_state=None)
  assert not [record for record in caplog.records if "No space left" in record.getMessage()]
  assert os.listdir(checkpoints.checkpoint_dir(tmp_path)) == ["2"]  # the partial save removed
