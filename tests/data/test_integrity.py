"""Damaged data files: a tfrecord truncated or corrupted after its index was cached, and a
truncated or bit-flipped .npz, become validation problems naming the file and the episode; the
trainer refuses them with the validator's message."""

import glob
import json
import struct
import zipfile

import ml_collections
import pytest

from envs.generation import load_episodes, save_episodes
from experiments.configs import methods, ptr_bridge
from ptr_jax import training_data
from ptr_jax.data import DataValidationError, load_index, npz, write_rlds_dataset
from ptr_jax.data import plan as plan_lib
from ptr_jax.data.index import cache_paths
from tests.data.toy_bridge import make_episode

SIZE = 16


def _episodes(count=3, length=3):
  return [make_episode(i, "bridge_data_v2", "toykitchen1", "pick_cube", "pick the cube", length,
                       image_size=SIZE) for i in range(count)]


def _damage_second_record(shard: str, how: str) -> None:
  """TFRecord framing: 8-byte length, 4-byte CRC, the record, 4-byte CRC."""
  with open(shard, "rb") as file:
    data = bytearray(file.read())
  (first_length,) = struct.unpack("<Q", data[:8])
  second = 16 + first_length
  if how == "truncate":
    data = data[:second + 30]
  elif how == "boundary":
    data = data[:second]
  else:  # a flipped bit inside the second record's bytes
    data[second + 12 + 200] ^= 0x10
  with open(shard, "wb") as file:
    file.write(bytes(data))


@pytest.mark.parametrize("how, error", [("truncate", "DataLossError: truncated record at"),
                                        ("flip", "DataLossError: corrupted record at"),
                                        ("boundary", "FailedPreconditionError: Input dataset was "
                                         "expected to contain 3 elements but contained only 1")])
def test_tfrecord_damaged_after_caching(tmp_path, how, error, run_validate_data):
  episodes = _episodes()
  write_rlds_dataset(episodes, str(tmp_path), "cut", image_size=SIZE)
  clean = load_index(str(tmp_path), "cut", image_size=SIZE)
  assert clean.report.ok and len(clean.records) == 3
  shard, = glob.glob(str(tmp_path / "cut" / "1.0.0" / "cut-train.tfrecord-*"))
  _damage_second_record(shard, how)

  index = load_index(str(tmp_path), "cut", image_size=SIZE, require_valid=False)
  first_key = clean.records[0].key
  assert [record.key for record in index.records] == [first_key], "rebuilt up to the damage"
  problem, = index.report.problems
  assert problem.startswith(f"{shard}: unreadable at its episode 1 (counting from 0), after "
                            f"{first_key}; 2 of its 3 episodes are not indexed ({error}")
  assert problem.endswith("): the file is damaged (truncated or corrupted); re-download or "
                          "re-write the dataset")
  assert "function_node" not in problem and "[Op:" not in problem
  # The stale cache was replaced, not kept.
  _, (cache,) = cache_paths(index.builder_dir)
  with open(cache) as file:
    assert json.load(file)["report"]["problems"] == [problem]

  code, output = run_validate_data([f"--data_dir={tmp_path}", "--dataset=cut",
                                 f"--image_size={SIZE}"])
  assert code == 1 and output.rstrip().endswith(index.report.format_problems())
  config = ptr_bridge.get_config("ptr,smoke")
  config.data.update(prior_path=str(tmp_path / "cut"), stored_image_size=SIZE)
  with pytest.raises(DataValidationError) as refused:
    training_data.load_datasets(config.data)
  assert str(refused.value) == index.report.format_problems()


def _npz_config(path: str) -> ml_collections.ConfigDict:
  return ml_collections.ConfigDict(dict(
      format="npz", prior_path=path, target_path=None, heldout_path=None, heldout_fraction=0.0,
      split_seed=0, image_size=SIZE, **methods.data_labels(num_placeholders=0)))


def _member_data_offset(path: str, name: str) -> int:
  """Where a stored (uncompressed) zip member's bytes begin: after its local header."""
  with zipfile.ZipFile(path) as archive:
    offset = archive.getinfo(name).header_offset
  with open(path, "rb") as file:
    file.seek(offset + 26)
    name_length, extra_length = struct.unpack("<HH", file.read(4))
  return offset + 30 + name_length + extra_length


def test_clean_npz_report(tmp_path, run_validate_data):
  path = str(tmp_path / "demos.npz")
  episodes = _episodes(length=4)
  episodes[1].actions[0, 3] = -0.3  # beyond the WidowX bound: a statistic, not a problem
  save_episodes(path, episodes)
  report = npz.report(path, load_episodes)
  assert report.ok and (report.episodes, report.steps) == (3, 12)
  assert report.layouts == {"v2": 3} and report.scene_counts == {"toykitchen1": [3, 12]}
  widowx = plan_lib.action_bounds(_npz_config(path))  # 'fixed', the default
  assert report.statistics.clipping_for(widowx).steps == 1
  code, output = run_validate_data([f"--npz_path={path}"])
  assert code == 0 and output.rstrip().endswith("problems: none")


def test_truncated_npz(tmp_path, run_validate_data):
  path = str(tmp_path / "demos.npz")
  save_episodes(path, _episodes())
  with open(path, "rb") as file:
    data = file.read()
  with open(path, "wb") as file:
    file.write(data[:len(data) // 2])
  assert npz.npz_problems(path) == [
      f"{path}: not a readable .npz file (BadZipFile: File is not a zip file): it is truncated "
      "or was not written completely; regenerate it (python -m launch.generate_data)"]
  with pytest.raises(DataValidationError) as refused:
    training_data.load_datasets(_npz_config(path))
  message = str(refused.value)
  assert message == (f"dataset {path} failed validation with 1 problem(s):\n"
                     f"  - {npz.npz_problems(path)[0]}")
  code, output = run_validate_data([f"--npz_path={path}"])
  assert code == 1 and output.rstrip().endswith(message)
  assert "scenes (" not in output, "nothing was read: no empty tables"


def test_bit_flipped_npz_names_the_member_and_episode(tmp_path, run_validate_data):
  path = str(tmp_path / "demos.npz")
  save_episodes(path, _episodes())
  offset = _member_data_offset(path, "1/actions.npy") + 150  # past the .npy header
  with open(path, "r+b") as file:
    file.seek(offset)
    byte = file.read(1)
    file.seek(offset)
    file.write(bytes([byte[0] ^ 0x01]))
  with pytest.raises(zipfile.BadZipFile, match="Bad CRC-32"):
    load_episodes(path)  # what numpy alone says: no dataset file, no episode
  with pytest.raises(DataValidationError) as refused:
    training_data.load_datasets(_npz_config(path))
  message = str(refused.value)
  assert message == (
      f"dataset {path} failed validation with 1 problem(s):\n"
      f"  - {path}: member 1/actions.npy (episode 1 of the file, counting from 0) is damaged "
      "(BadZipFile: Bad CRC-32 for file '1/actions.npy'); regenerate the file "
      "(python -m launch.generate_data)")
  code, output = run_validate_data([f"--npz_path={path}", "--json"])
  assert code == 1 and json.loads(output)["problems"] == [message.split("\n  - ")[1]]
