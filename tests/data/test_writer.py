"""Writer -> reader round trip in the bridge_dataset 1.0.0 layout, and atomic writing."""

import os

import numpy as np
import pytest

from tests.data.toy_bridge import DATASET_NAME, IMAGE_SIZE, make_episode
from ptr_jax.data import CAMERA_KEYS, expected_layout, write_rlds_dataset, writer
from ptr_jax.data import rlds_io


def _read_all(builder_dir):
  """Every episode, images decoded, as numpy dicts keyed by episode_id."""
  _, tfds = rlds_io.import_tf()
  builder = tfds.builder_from_directory(builder_dir)
  episodes = {}
  for split in builder.info.splits:
    for episode in tfds.as_numpy(builder.as_dataset(split=split)):
      steps = list(episode["steps"])
      episodes[int(episode["episode_metadata"]["episode_id"])] = (split, episode, steps)
  return builder, episodes


def test_round_trip(bridge_data_dir, episodes):
  builder_dir = os.path.join(bridge_data_dir, DATASET_NAME, "1.0.0")
  builder, stored = _read_all(builder_dir)
  assert rlds_io.features_layout(builder.info.features) == expected_layout(IMAGE_SIZE)
  splits = builder.info.splits
  assert splits["train"].num_examples == 8 and splits["val"].num_examples == 2
  assert sorted(stored) == [episode.episode_id for episode in episodes]
  for episode in episodes:
    split, record, steps = stored[episode.episode_id]
    length = len(episode)
    metadata = record["episode_metadata"]
    assert metadata["file_path"].decode() == episode.file_path
    assert split == episode.file_path.split("/")[-2]
    assert not any(metadata[f"has_{camera}"] for camera in CAMERA_KEYS)
    assert bool(metadata["has_language"]) == bool(episode.language_instruction)
    assert len(steps) == length
    np.testing.assert_array_equal(np.stack([s["observation"]["state"] for s in steps]),
                                  episode.states)
    np.testing.assert_array_equal(np.stack([s["action"] for s in steps]), episode.actions)
    np.testing.assert_array_equal([s["is_first"] for s in steps], np.arange(length) == 0)
    last = np.arange(length) == length - 1
    for key in ("is_last", "is_terminal", "reward"):
      np.testing.assert_array_equal([s[key] for s in steps], last, err_msg=key)
    np.testing.assert_array_equal([s["discount"] for s in steps], np.ones(length))
    assert {s["language_instruction"].decode() for s in steps} == {episode.language_instruction}
    assert steps[0]["language_embedding"].shape == (512,)
    assert steps[0]["language_embedding"].dtype == np.float32
    for camera in CAMERA_KEYS:
      frames = np.stack([s["observation"][camera] for s in steps])
      assert frames.shape == (length, IMAGE_SIZE, IMAGE_SIZE, 3) and frames.dtype == np.uint8
      if camera in episode.images:  # JPEG is lossy: close, not equal
        error = np.abs(frames.astype(int) - episode.images[camera].astype(int))
        assert error.mean() < 3, (camera, error.mean())
      else:
        assert frames.max() <= 2, f"padded {camera} should decode to zeros"


def test_images_stored_as_jpeg(bridge_data_dir):
  _, tfds = rlds_io.import_tf()
  builder = tfds.builder_from_directory(os.path.join(bridge_data_dir, DATASET_NAME, "1.0.0"))
  decoders = {"steps": {"observation": {"image_0": tfds.decode.SkipDecoding()}}}
  episode = next(iter(tfds.as_numpy(builder.as_dataset(split="train", decoders=decoders))))
  jpeg = next(iter(episode["steps"]))["observation"]["image_0"]
  assert jpeg[:2] == b"\xff\xd8", "frames must be JPEG-encoded"


def test_resizes_frames_to_image_size(tmp_path):
  episode = make_episode(0, "sim", "kitchen_a", "pick_cube", "pick the cube", 3, image_size=16)
  builder_dir = write_rlds_dataset([episode], str(tmp_path), "resized", image_size=8)
  builder, stored = _read_all(builder_dir)
  assert builder.info.features["steps"]["observation"]["image_0"].shape == (8, 8, 3)
  assert stored[0][2][0]["observation"]["image_0"].shape == (8, 8, 3)


def test_refuses_to_overwrite_and_overwrites_when_asked(tmp_path):
  first = [make_episode(0, "sim", "kitchen_a", "pick_cube", "pick", 3, image_size=8)]
  second = [make_episode(5, "sim", "kitchen_a", "pick_cube", "pick", 4, image_size=8)]
  write_rlds_dataset(first, str(tmp_path), "twice", image_size=8)
  with pytest.raises(FileExistsError, match="overwrite=True"):
    write_rlds_dataset(second, str(tmp_path), "twice", image_size=8)
  builder_dir = write_rlds_dataset(second, str(tmp_path), "twice", image_size=8, overwrite=True)
  assert list(_read_all(builder_dir)[1]) == [5]
  assert sorted(os.listdir(tmp_path)) == ["twice"], "no staging folders may remain"


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
  episodes = [make_episode(0, "sim", "kitchen_a", "pick_cube", "pick", 3, image_size=8)]

  def fail(*args, **kwargs):
    raise RuntimeError("disk full")

  monkeypatch.setattr(writer, "_write_split", fail)
  with pytest.raises(RuntimeError, match="disk full"):
    write_rlds_dataset(episodes, str(tmp_path), "broken", image_size=8)
  assert os.listdir(tmp_path) == []


def test_rejects_episodes_off_the_layout(tmp_path):
  episode = make_episode(0, "sim", "kitchen_a", "pick_cube", "pick", 3, image_size=8)
  episode.states = episode.states[:, :6]
  with pytest.raises(ValueError, match=r"states \(3, 7\)"):
    write_rlds_dataset([episode], str(tmp_path), "bad", image_size=8)
  duplicate = [make_episode(1, "sim", "k", "t", "x", 3, image_size=8)] * 2
  with pytest.raises(ValueError, match="unique"):
    write_rlds_dataset(duplicate, str(tmp_path), "bad", image_size=8)
  assert os.listdir(tmp_path) == []
