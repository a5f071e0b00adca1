"""Tiny episodes for datasets in exactly the bridge layout (shared by the tests/data fixtures).

  python -m tests.data.toy_bridge DATA_DIR    # writes DATA_DIR/toy_bridge and DATA_DIR/toy_targets

writes the fixture for trying launch.validate_data and launch.inspect_data (docs/data.md).

The episodes cover what the loader must handle: several scenes including prefixed and suffixed
toykitchen6 variants, empty instructions (task from the folder), zero-padded cameras, a second
real camera on some episodes, varying lengths and both TFDS splits. Every state encodes its
episode and step (state[0] = episode_id, state[1] = step), so a test can tell which transition a
batch row came from.
"""

from __future__ import annotations

import sys

import numpy as np

from ptr_jax.data import Episode, make_file_path, write_rlds_dataset

IMAGE_SIZE = 32
DATASET_NAME = "toy_bridge"
TARGETS_NAME = "toy_targets"

# (collection, scene folder, task folder, instruction, length, cameras, split)
EPISODE_SPECS = (
    ("bridge_data_v2", "datacol1_toykitchen6", "put_spoon_in_pot", "Put the spoon in the pot.", 6,
     ("image_0",), "train"),
    ("bridge_data_v2", "toykitchen6_room8052", "put_spoon_in_pot", "put the spoon in the pot", 5,
     ("image_0", "image_1"), "train"),
    ("bridge_data_v2", "deepthought_toykitchen6_bww", "open_drawer", "", 4, ("image_0",), "train"),
    ("bridge_data_v2", "toykitchen2", "put_spoon_in_pot", "put the spoon in the pot", 7,
     ("image_0",), "train"),
    ("bridge_data_v2", "datacol2_toykitchen2", "put_carrot_on_plate", "", 3, ("image_0",),
     "train"),
    ("bridge_data_v1/berkeley", "toysink3_bww", "put_carrot_on_plate", "put carrot on plate", 8,
     ("image_0", "image_1"), "train"),
    ("bridge_data_v2", "tabletop_white_tray", "open_drawer", "open the drawer", 2, ("image_0",),
     "train"),
    ("bridge_data_v2", "toykitchen2", "open_drawer", "open the drawer", 9, ("image_0",), "val"),
    ("bridge_data_v2", "datacol1_toykitchen6", "put_carrot_on_plate", "", 5, ("image_0",), "val"),
    ("bridge_data_v2", "toysink3_bww", "put_spoon_in_pot", "put the spoon in the pot", 6,
     ("image_0",), "train"),
)


def make_episode(episode_id: int, collection: str, scene: str, task: str, instruction: str,
                 length: int, cameras=("image_0",), split: str = "train",
                 image_size: int = IMAGE_SIZE, truncated: bool = False) -> Episode:
  """A synthetic episode with in-bounds actions and smooth (JPEG-friendly) frames; the path is
  in BridgeData V1's layout for a "bridge_data_v1/<institution>" collection, else V2's."""
  rng = np.random.default_rng(episode_id)
  states = rng.uniform(-0.5, 0.5, (length, 7)).astype(np.float32)
  states[:, 0] = episode_id
  states[:, 1] = np.arange(length)
  actions = rng.uniform(-0.04, 0.04, (length, 7)).astype(np.float32)
  actions[:, 3:6] = rng.uniform(-0.2, 0.2, (length, 3))
  actions[:, 6] = rng.integers(0, 2, length)
  ramp = np.linspace(40, 200, image_size, dtype=np.float32)
  images = {}
  for camera_number, camera in enumerate(cameras):
    frames = np.empty((length, image_size, image_size, 3), np.uint8)
    for step in range(length):
      shift = 10 * step + 30 * camera_number + 7 * episode_id
      frames[step, :, :, 0] = np.clip(ramp[None, :] + shift % 50, 0, 255)
      frames[step, :, :, 1] = np.clip(ramp[:, None], 0, 255)
      frames[step, :, :, 2] = 100 + shift % 100
    images[camera] = frames
  # BridgeData V1 paths have no run folder; the others (V2's layout) take the id as their run.
  run = None if collection.startswith("bridge_data_v1/") else f"{episode_id:02d}"
  file_path = make_file_path(collection, scene, task, run, split)
  return Episode(images=images, states=states, actions=actions, language_instruction=instruction,
                 file_path=file_path, episode_id=episode_id, truncated=truncated)


def target_episodes() -> list[Episode]:
  """Three toykitchen6 demos of a task the fixture does not hold: a target set of its own."""
  return [make_episode(100 + i, "bridge_data_v2", "toykitchen6", "put_cup_in_bowl",
                       "put the cup in the bowl", 4 + i) for i in range(3)]


def main(argv: list[str]) -> None:
  if len(argv) != 2:
    raise SystemExit(f"usage: python -m tests.data.toy_bridge DATA_DIR (got {argv[1:]})")
  episodes = [make_episode(episode_id, *spec) for episode_id, spec in enumerate(EPISODE_SPECS)]
  for name, written in ((DATASET_NAME, episodes), (TARGETS_NAME, target_episodes())):
    print(write_rlds_dataset(written, argv[1], name, image_size=IMAGE_SIZE, overwrite=True))


if __name__ == "__main__":
  main(sys.argv)
