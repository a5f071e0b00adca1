"""file_path parsing and scene/task normalisation."""

import pytest

from ptr_jax.data import make_file_path, normalize_scene, normalize_task, parse_file_path


def test_parse_bridge_v2_path():
  source = parse_file_path("/nfs/datasets/bridge_data_all/numpy_256/bridge_data_v2/"
                           "datacol2_toykitchen7/drawer_pnp/01/train/out.npy")
  assert (source.collection, source.scene_folder, source.task_folder, source.run,
          source.split) == ("bridge_data_v2", "datacol2_toykitchen7", "drawer_pnp", "01", "train")


def test_parse_multi_segment_collection_and_scripted_marker():
  source = parse_file_path("/x/numpy_256/bridge_data_v1/berkeley/toysink3_bww/put_cup/19/val/out.npy")
  assert source.collection == "bridge_data_v1/berkeley"
  assert source.scene_folder == "toysink3_bww" and source.split == "val"
  scripted = parse_file_path("/x/scripted_numpy_256/scripted/tabletop/pick_cube/03/train/out.npy")
  assert (scripted.collection, scripted.scene_folder, scripted.task_folder) == (
      "scripted", "tabletop", "pick_cube")


def test_make_file_path_round_trips():
  path = make_file_path("sim", "kitchen_a", "put_cube_in_left_bin", "07", "val")
  source = parse_file_path(path)
  assert (source.collection, source.scene_folder, source.task_folder, source.run,
          source.split) == ("sim", "kitchen_a", "put_cube_in_left_bin", "07", "val")


@pytest.mark.parametrize("path", ["/data/raw/toykitchen6/task/00/train/out.npy",
                                  "/x/numpy_256/toykitchen6/task/train/out.npy"])
def test_parse_rejects_other_grammars(path):
  with pytest.raises(ValueError, match="file_path"):
    parse_file_path(path)


@pytest.mark.parametrize("folder, scene", [
    ("toykitchen6", "toykitchen6"),
    ("datacol1_toykitchen6", "toykitchen6"),
    ("toykitchen6_room8052", "toykitchen6"),
    ("deepthought_toykitchen6_bww", "toykitchen6"),
    ("datacol2_toykitchen7", "toykitchen7"),
    ("minsky_folding_table_white_tray", "folding_table"),
    ("ToySink3_BWW", "toysink3"),
    ("tool_chest", "tool_chest"),
])
def test_normalize_scene(folder, scene):
  assert normalize_scene(folder) == scene


def test_normalize_task_uses_instruction_then_folder():
  assert normalize_task("Put the spoon in the pot.", "put_spoon_in_pot") == "put the spoon in the pot"
  assert normalize_task("  PUT  the   spoon\tin the pot ", "") == "put the spoon in the pot"
  assert normalize_task("", "put_spoon_in_pot") == "put spoon in pot"
  with pytest.raises(ValueError, match="empty"):
    normalize_task("", "")
