"""The real-robot path end to end on CPU: a bridge-layout dataset of BridgeData V1 and V2
episodes written by the project's writer, validated, filtered by ptr_bridge's scenario filter
(toykitchen6 held out), streamed through the tf.data loader, 10 updates, a checkpoint, and
`load_policy` on it with the dataset's own action bounds."""

import os

import numpy as np

from experiments.configs import ptr_bridge
from ptr_jax import checkpoints, train, training_data
from ptr_jax.policy import load_policy
from ptr_jax.data import RldsTransitionSource, load_index, write_rlds_dataset
from ptr_jax.data import plan as plan_lib
from tests import conftest
from tests.data.toy_bridge import make_episode

STORED_SIZE = 32
# (collection, scene folder, task folder, instruction, length); V1 paths have no run folder.
PRIOR = (
    ("bridge_data_v1/berkeley", "toykitchen6", "put_corn_in_pot", "put corn in pot", 6),  # held out
    ("bridge_data_v1/berkeley", "toysink1_room8052", "put_pan_in_sink", "put pan in sink", 7),
    ("bridge_data_v1/berkeley", "toykitchen2_room8052", "put_spoon_in_pot", "", 5),
    ("bridge_data_v2", "datacol1_toykitchen6", "put_spoon_in_pot", "put spoon in pot", 6),  # out
    ("bridge_data_v2", "datacol2_toykitchen2", "put_carrot_on_plate", "put carrot on plate", 8),
    ("bridge_data_v2", "toykitchen7", "open_drawer", "open the drawer", 6),  # not pick-and-place
    ("rss", "toykitchen2", "pnp_sweep", "", 6),
)
HELD_OUT = {0, 3, 5}


def test_v1_and_v2_bridge_data_train_stream_and_load_policy(tmp_path):
  prior = [make_episode(i, *spec, image_size=STORED_SIZE) for i, spec in enumerate(PRIOR)]
  prior[4].actions[2, 5] = -0.31  # a real-looking yaw delta beyond the WidowX's 0.25 rad
  targets = [make_episode(100 + i, "bridge_data_v2", "toykitchen6", "put_cup_in_bowl",
                          "put the cup in the bowl", 5, image_size=STORED_SIZE) for i in range(3)]
  write_rlds_dataset(prior, str(tmp_path), "bridge", image_size=STORED_SIZE)
  write_rlds_dataset(targets, str(tmp_path), "targets", image_size=STORED_SIZE)
  written = {name: sorted(os.listdir(tmp_path / name / "1.0.0")) for name in ("bridge", "targets")}
  index = load_index(str(tmp_path), "bridge", image_size=STORED_SIZE)  # validated
  assert index.report.layouts == {"v1": 3, "v2": 4}

  config = ptr_bridge.get_config("ptr,smoke")  # pnp_heldout_toykitchen6
  config.agent = conftest.tiny_cql_config()
  config.data.update(prior_path=str(tmp_path / "bridge"), target_path=str(tmp_path / "targets"),
                     heldout_fraction=0.0, stream_prior=True, stored_image_size=STORED_SIZE,
                     image_size=conftest.IMAGE_SIZE, shuffle_buffer=32, num_threads=1)
  config.pretrain.update(num_steps=10, batch_size=8, log_every=5, checkpoint_every=10)
  plan = plan_lib.check(config.data)
  kept = {record.episode_id for record in plan.selections["prior"].records}
  assert kept == set(range(len(PRIOR))) - HELD_OUT
  assert {record.layout for record in plan.selections["prior"].records} == {"v1", "v2"}

  data, _ = training_data.experiment_data(config, "pretrain")
  assert isinstance(data.prior, RldsTransitionSource)
  assert {record.episode_id for record in data.prior.records} == kept
  bounds = index.report.statistics.dataset_bounds()
  assert data.transitions.action_bounds == bounds  # action_normalization="dataset"
  streamed = {int(episode) for episode in data.prior.sample(64).states[:, 0]}
  assert streamed <= kept and not streamed & HELD_OUT
  workdir = str(tmp_path / "run" / "pretrain")
  result = train.train(config, workdir, data=data, phase="pretrain", progress=False)
  assert result.step == 10 and checkpoints.all_steps(workdir) == [10]
  assert result.metrics and all(np.isfinite(value) for value in result.metrics.values())

  policy = load_policy(workdir)
  assert policy.step == 10 and policy.action_bounds == bounds
  # The kept prior tasks (empty instructions named by their task folders), then the target task
  # in the first reserved slot.
  assert policy.vocab.names[:5] == ("pnp sweep", "put carrot on plate", "put pan in sink",
                                    "put spoon in pot", "put the cup in the bowl")
  for name, files in written.items():
    assert sorted(os.listdir(tmp_path / name / "1.0.0")) == files, "nothing written beside data"
  images = np.zeros((2, STORED_SIZE, STORED_SIZE, 3), np.uint8)
  actions = policy(images, np.zeros((2, 7), np.float32), "put pan in sink")
  assert actions.shape == (2, 7)
  assert np.all(actions >= np.asarray(bounds.low) - 1e-6)
  assert np.all(actions <= np.asarray(bounds.high) + 1e-6)
