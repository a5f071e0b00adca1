"""Session-scoped tiny datasets in exactly the bridge layout (episodes from toy_bridge)."""

import os

import pytest

from ptr_jax.data import Episode, load_index, write_rlds_dataset
from tests.data.toy_bridge import DATASET_NAME, EPISODE_SPECS, IMAGE_SIZE, make_episode


@pytest.fixture(scope="session", autouse=True)
def index_cache_home(tmp_path_factory):
  """The user cache the metadata indexes go to (XDG_CACHE_HOME), a temporary folder for the
  session so that tests never write into the developer's ~/.cache; subprocesses inherit it."""
  previous = os.environ.get("XDG_CACHE_HOME")
  os.environ["XDG_CACHE_HOME"] = str(tmp_path_factory.mktemp("cache_home"))
  yield os.environ["XDG_CACHE_HOME"]
  if previous is None:
    del os.environ["XDG_CACHE_HOME"]
  else:
    os.environ["XDG_CACHE_HOME"] = previous


@pytest.fixture(scope="session")
def episodes() -> list[Episode]:
  return [make_episode(episode_id, *spec) for episode_id, spec in enumerate(EPISODE_SPECS)]


@pytest.fixture(scope="session")
def bridge_data_dir(tmp_path_factory, episodes) -> str:
  """A data_dir holding DATASET_NAME (the EPISODE_SPECS episodes, 32x32 frames)."""
  data_dir = str(tmp_path_factory.mktemp("bridge_data"))
  write_rlds_dataset(episodes, data_dir, DATASET_NAME, image_size=IMAGE_SIZE)
  return data_dir


@pytest.fixture(scope="session")
def bridge_index(bridge_data_dir):
  return load_index(bridge_data_dir, DATASET_NAME, image_size=IMAGE_SIZE)


@pytest.fixture
def run_validate_data(capsys):
  """Runs `launch.validate_data` in this process with the given flags: (exit code, stdout)."""
  from absl import flags
  from launch import validate_data

  def run(argv):
    flags.FLAGS.unparse_flags()
    flags.FLAGS(["validate_data"] + argv)
    try:
      with pytest.raises(SystemExit) as exit_info:
        validate_data.main([])
    finally:
      flags.FLAGS.unparse_flags()
    return exit_info.value.code, capsys.readouterr().out
  return run
