"""The metadata index: parsing, normalisation, camera detection, caching, selection, splitting."""

import json
import os

import pytest

from tests.data.toy_bridge import DATASET_NAME, EPISODE_SPECS, IMAGE_SIZE
from ptr_jax.data import EpisodeFilter, load_index, select_episodes, split_by_episode
from ptr_jax.data.index import INDEX_FILENAME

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
  assert -0.05 <= min(report.action_min[:3]) and max(report.action_max[:3]) <= 0.05


def test_index_cached_beside_the_data(bridge_data_dir, bridge_index):
  cache = os.path.join(bridge_index.builder_dir, INDEX_FILENAME)
  assert os.path.isfile(cache)
  with open(cache) as file:
    assert len(json.load(file)["records"]) == len(EPISODE_SPECS)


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
  cached["fingerprint"]["tfds_metadata_sha256"] = "stale"
  with open(index_path, "w") as file:
    json.dump(cached, file)
  stale = load_index(bridge_data_dir, DATASET_NAME, image_size=IMAGE_SIZE, index_path=index_path)
  assert stale.records == built.records, "a stale cache must be rebuilt"


def test_held_out_scene_filter(bridge_index):
  kept = select_episodes(bridge_index.records, EpisodeFilter(exclude_scenes=("toykitchen6",)))
  assert sorted(record.episode_id for record in kept) == [3, 4, 5, 6, 7, 9]
  only = select_episodes(bridge_index.records, EpisodeFilter(scenes=("datacol1_toykitchen6",)))
  assert sorted(record.episode_id for record in only) == TOYKITCHEN6_IDS


def test_task_split_and_length_filters(bridge_index):
  def ids(**kwargs):
    return sorted(r.episode_id for r in select_episodes(bridge_index.records, EpisodeFilter(**kwargs)))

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
