"""The metadata index: layouts, normalisation, cameras, truncation, caching, selection, splits."""

import glob
import json
import os

import pytest

from tests.data.toy_bridge import DATASET_NAME, EPISODE_SPECS, IMAGE_SIZE, make_episode
from ptr_jax.data import (EpisodeFilter, load_index, select_episodes, split_by_episode,
                          write_rlds_dataset)
from ptr_jax.data.index import INDEX_FILENAME, cache_paths
from ptr_jax.types import ActionBounds

TOYKITCHEN6_IDS = [0, 1, 2, 8]


def test_records_parse_and_normalise(bridge_index):
  records = {record.episode_id: record for record in bridge_index.records}
  assert sorted(records) == list(range(len(EPISODE_SPECS)))
  assert [records[i].length for i in sorted(records)] == [spec[4] for spec in EPISODE_SPECS]
  assert records[0].scene_folder == "datacol1_toykitchen6" and records[0].scene == "toykitchen6"
  assert {records[i].scene for i in TOYKITCHEN6_IDS} == {"toykitchen6"}
  assert records[5].collection == "bridge_data_v1/berkeley" and records[5].scene == "toysink3"
  assert records[0].task == "put the spoon in the pot"
  assert records[2].instruction == "" and records[2].task == "open drawer"  # task folder
  assert records[7].split == "val" and records[0].split == "train"
  assert bridge_index.report.scenes == ["tabletop", "toykitchen2", "toykitchen6", "toysink3"]
  assert bridge_index.report.tasks == ["open drawer", "open the drawer", "put carrot on plate",
                                       "put the spoon in the pot"]


def test_cameras_detected_from_pixels(bridge_index):
  for record in bridge_index.records:
    expected = EPISODE_SPECS[record.episode_id][5]
    assert record.cameras == expected, record
  assert bridge_index.report.cameras == ["image_0", "image_1"]


def test_report_counts_and_ranges(bridge_index):
  report = bridge_index.report
  assert report.ok, report.problems
  assert report.episodes == len(EPISODE_SPECS)
  assert report.steps == sum(spec[4] for spec in EPISODE_SPECS)
  assert report.state_min[0] == 0 and report.state_max[0] == len(EPISODE_SPECS) - 1
  statistics = report.statistics
  assert statistics.steps == report.steps
  assert -0.04 <= min(statistics.min[:3]) and max(statistics.max[:3]) <= 0.04
  assert report.layouts == {"v1": 1, "v2": len(EPISODE_SPECS) - 1}
  assert report.scene_counts["toykitchen6"] == [4, 6 + 5 + 4 + 5]
  assert report.task_counts["open the drawer"] == [2, 2 + 9]


def test_index_cached_in_the_user_cache_not_beside_the_data(bridge_index, index_cache_home):
  """Nothing is written into the dataset directory unless asked: the TFDS files only."""
  assert not any(name.startswith(INDEX_FILENAME) for name in os.listdir(bridge_index.builder_dir))
  readable, (writable,) = cache_paths(bridge_index.builder_dir)
  assert readable == [os.path.join(bridge_index.builder_dir, INDEX_FILENAME), writable]
  assert writable.startswith(os.path.join(index_cache_home, "ptr_jax", "index",
                                          "toy_bridge-1.0.0-"))
  with open(writable) as file:
    assert len(json.load(file)["records"]) == len(EPISODE_SPECS)


def test_cache_beside_the_data_when_asked(tmp_path):
  write_rlds_dataset([make_episode(i, "bridge_data_v2", "toykitchen1", "pick_cube", "pick", 3)
                      for i in range(2)], str(tmp_path), "beside", image_size=IMAGE_SIZE)
  builder_dir = str(tmp_path / "beside" / "1.0.0")
  before = sorted(os.listdir(builder_dir))
  load_index(str(tmp_path), "beside", image_size=IMAGE_SIZE)
  assert sorted(os.listdir(builder_dir)) == before
  load_index(str(tmp_path), "beside", image_size=IMAGE_SIZE, cache_beside_data=True)
  assert sorted(os.listdir(builder_dir)) == sorted(before + [INDEX_FILENAME])
  # A cache beside the data is read first (a shared copy's users reuse it).
  beside = os.path.join(builder_dir, INDEX_FILENAME)
  with open(beside) as file:
    cached = json.load(file)
  cached["records"][0]["scene"] = "from beside"
  with open(beside, "w") as file:
    json.dump(cached, file)
  assert load_index(str(tmp_path), "beside", image_size=IMAGE_SIZE).records[0].scene == \
      "from beside"


def test_read_only_dataset_with_a_stale_cache_beside_it(tmp_path):
  """The rebuilt index goes to the user cache, so it is not rebuilt on every run."""
  write_rlds_dataset([make_episode(0, "bridge_data_v2", "toykitchen1", "pick_cube", "pick", 3)],
                     str(tmp_path), "shared", image_size=IMAGE_SIZE)
  builder_dir = str(tmp_path / "shared" / "1.0.0")
  load_index(str(tmp_path), "shared", image_size=IMAGE_SIZE, cache_beside_data=True)
  beside = os.path.join(builder_dir, INDEX_FILENAME)
  with open(beside) as file:
    cached = json.load(file)
  cached["fingerprint"]["format"] = -1  # stale
  with open(beside, "w") as file:
    json.dump(cached, file)
  # Unwritable beside the data (a folder where the temporary file would go; chmod would not stop
  # a test running as root).
  os.mkdir(f"{beside}.tmp-{os.getpid()}")
  load_index(str(tmp_path), "shared", image_size=IMAGE_SIZE)
  _, (_, user) = cache_paths(builder_dir)
  with open(user) as file:
    assert json.load(file)["records"][0]["scene"] == "toykitchen1"


def test_cache_is_used_and_invalidated(bridge_data_dir, tmp_path):
  index_path = str(tmp_path / "index.json")
  built = load_index(bridge_data_dir, DATASET_NAME, image_size=IMAGE_SIZE, index_path=index_path)
  with open(index_path) as file:
    cached = json.load(file)
  cached["records"][0]["scene"] = "edited"
  with open(index_path, "w") as file:
    json.dump(cached, file)
  from_cache = load_index(bridge_data_dir, DATASET_NAME, image_size=IMAGE_SIZE,
                          index_path=index_path)
  assert from_cache.records[0].scene == "edited", "a current cache must be read, not rebuilt"
  rebuilt = load_index(bridge_data_dir, DATASET_NAME, image_size=IMAGE_SIZE,
                       index_path=index_path, rebuild=True)
  assert rebuilt.records == built.records
  cached["fingerprint"]["files"][0][1] += 1  # a data file of another size
  with open(index_path, "w") as file:
    json.dump(cached, file)
  stale = load_index(bridge_data_dir, DATASET_NAME, image_size=IMAGE_SIZE, index_path=index_path)
  assert stale.records == built.records, "a stale cache must be rebuilt"


def test_cache_is_keyed_on_the_shard_files(tmp_path):
  """Rewriting a shard in place (same size, new mtime) rebuilds the index."""
  write_rlds_dataset([make_episode(0, "bridge_data_v2", "toykitchen1", "pick_cube", "pick", 3)],
                     str(tmp_path), "keyed", image_size=IMAGE_SIZE)
  index_path = str(tmp_path / "index.json")
  load_index(str(tmp_path), "keyed", image_size=IMAGE_SIZE, index_path=index_path)
  with open(index_path) as file:
    cached = json.load(file)
  names = [name for name, _, _ in cached["fingerprint"]["files"]]
  assert "dataset_info.json" in names and "features.json" in names
  assert any(".tfrecord-" in name for name in names)
  cached["records"][0]["scene"] = "edited"
  with open(index_path, "w") as file:
    json.dump(cached, file)
  shard = next(path for path in glob.glob(str(tmp_path / "keyed" / "1.0.0" / "*.tfrecord-*")))
  stat = os.stat(shard)
  os.utime(shard, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
  index = load_index(str(tmp_path), "keyed", image_size=IMAGE_SIZE, index_path=index_path)
  assert index.records[0].scene == "toykitchen1", "a shard newer than its cache must rebuild it"


def test_cache_without_requested_bounds_is_rebuilt(bridge_data_dir, tmp_path):
  index_path = str(tmp_path / "index.json")
  load_index(bridge_data_dir, DATASET_NAME, image_size=IMAGE_SIZE, index_path=index_path)
  wide = ActionBounds((-0.02,) * 6 + (0.0,), (0.02,) * 6 + (1.0,))
  index = load_index(bridge_data_dir, DATASET_NAME, image_size=IMAGE_SIZE, index_path=index_path,
                     action_bounds=wide)
  clipping = index.report.statistics.clipping_for(wide)
  assert clipping is not None and clipping.name == "requested" and clipping.steps > 0
  assert index.report.statistics.clipping_for(ActionBounds()).steps == 0


def test_v1_and_v2_paths_of_several_collections(tmp_path):
  """Written by the project's bridge writer, read back with each layout's real scene and task."""
  specs = [  # (collection, scene folder, task folder, instruction, length)
      ("bridge_data_v1/berkeley", "toykitchen6", "put_corn_in_pot", "", 3),
      ("bridge_data_v1/berkeley", "toysink1_room8052", "put_pan_into_sink", "put pan in sink", 4),
      ("bridge_data_v2", "datacol2_toykitchen7", "drawer_pnp", "open the drawer", 3),
      ("bridge_data_v2", "deepthought_toykitchen6_bww", "put_corn_in_pot", "", 5),
      ("rss", "toykitchen2", "pnp_sweep", "sweep the beans", 3),
      ("icra", "toykitchen1", "put_pot_in_sink", "", 2),
  ]
  write_rlds_dataset([make_episode(i, *spec) for i, spec in enumerate(specs)], str(tmp_path),
                     "layouts", image_size=IMAGE_SIZE)
  index = load_index(str(tmp_path), "layouts", image_size=IMAGE_SIZE)
  fields = [(r.layout, r.collection, r.scene, r.task) for r in index.records]
  assert fields == [
      ("v1", "bridge_data_v1/berkeley", "toykitchen6", "put corn in pot"),
      ("v1", "bridge_data_v1/berkeley", "toysink1", "put pan in sink"),
      ("v2", "bridge_data_v2", "toykitchen7", "open the drawer"),
      ("v2", "bridge_data_v2", "toykitchen6", "put corn in pot"),
      ("v2", "rss", "toykitchen2", "sweep the beans"),
      ("v2", "icra", "toykitchen1", "put pot in sink")]
  assert index.report.layouts == {"v1": 2, "v2": 4}
  assert index.report.scene_counts["toykitchen6"] == [2, 8]
  kept = select_episodes(index.records, EpisodeFilter(exclude_scenes=("toykitchen6",)))
  assert [record.episode_id for record in kept] == [1, 2, 4, 5]


def test_truncated_episodes_are_counted_not_problems(tmp_path):
  episodes = [make_episode(0, "bridge_data_v2", "toykitchen1", "pick_cube", "pick", 4),
              make_episode(1, "bridge_data_v2", "toykitchen1", "pick_cube", "pick", 5,
                           truncated=True)]
  write_rlds_dataset(episodes, str(tmp_path), "cut", image_size=IMAGE_SIZE)
  index = load_index(str(tmp_path), "cut", image_size=IMAGE_SIZE)
  assert index.report.ok and [record.truncated for record in index.records] == [False, True]
  assert index.report.truncated == 1 and index.report.truncated_example == index.records[1].key
  line = index.report.truncation_line()
  assert line.startswith("truncated episodes: 1 of 2 have no is_last step")
  assert "their last steps get no reward and are not terminal" in line
  assert "drop_truncated=True" in line
  kept = select_episodes(index.records, EpisodeFilter(drop_truncated=True))
  assert [record.episode_id for record in kept] == [0]
  assert len(select_episodes(index.records, EpisodeFilter())) == 2


def test_filter_describes_what_it_changes():
  assert EpisodeFilter().describe() == "every episode"
  assert EpisodeFilter(exclude_scenes=("toykitchen6",), drop_truncated=True).describe() == \
      "exclude_scenes=('toykitchen6',), drop_truncated=True"


def test_held_out_scene_filter(bridge_index):
  kept = select_episodes(bridge_index.records, EpisodeFilter(exclude_scenes=("toykitchen6",)))
  assert sorted(record.episode_id for record in kept) == [3, 4, 5, 6, 7, 9]
  only = select_episodes(bridge_index.records, EpisodeFilter(scenes=("datacol1_toykitchen6",)))
  assert sorted(record.episode_id for record in only) == TOYKITCHEN6_IDS


def test_task_split_and_length_filters(bridge_index):
  def ids(**kwargs):
    selected = select_episodes(bridge_index.records, EpisodeFilter(**kwargs))
    return sorted(record.episode_id for record in selected)

  assert ids(task_pattern="pnp|^put") == [0, 1, 3, 4, 5, 8, 9]
  assert ids(task_pattern="put_carrot") == [4, 5, 8]  # matches the task folder
  assert ids(tasks=("Put the spoon in the pot.",)) == [0, 1, 3, 9]
  assert ids(exclude_tasks=("open drawer", "open the drawer")) == [0, 1, 3, 4, 5, 8, 9]
  assert ids(splits=("val",)) == [7, 8]
  assert ids(min_length=3) == [0, 1, 2, 3, 4, 5, 7, 8, 9]
  assert ids(task_pattern="^put", exclude_scenes=("toykitchen6",)) == [3, 4, 5, 9]


def test_split_by_episode_is_seeded_and_disjoint(bridge_index):
  records = list(bridge_index.records)
  train, val = split_by_episode(records, 0.3, seed=1)
  assert len(val) == 3 and len(train) == 7
  assert {r.key for r in train}.isdisjoint({r.key for r in val})
  assert {r.key for r in train} | {r.key for r in val} == {r.key for r in records}
  again_train, again_val = split_by_episode(records[::-1], 0.3, seed=1)
  assert {r.key for r in again_val} == {r.key for r in val}, "the split must not depend on order"
  other_seeds = [{r.key for r in split_by_episode(records, 0.3, seed=s)[1]} for s in range(2, 6)]
  assert any(keys != {r.key for r in val} for keys in other_seeds)
  assert len(split_by_episode(records[:2], 0.01, seed=0)[1]) == 1
  with pytest.raises(ValueError, match="val_fraction"):
    split_by_episode(records, 1.0, seed=0)
