"""file_path parsing of BridgeData's V1 and V2 layouts, and scene/task normalisation."""

import pytest

from ptr_jax.data import make_file_path, normalize_scene, normalize_task, parse_file_path

ROOT = "/nfs/kun2/users/homer/datasets/bridge_data_all"


def _fields(source):
  return (source.layout, source.collection, source.scene_folder, source.task_folder, source.run,
          source.split)


@pytest.mark.parametrize("path, fields", [
    # BridgeData V2: collection/scene/task/run/split, the run numeric.
    (f"{ROOT}/numpy_256/bridge_data_v2/datacol2_toykitchen7/drawer_pnp/01/train/out.npy",
     ("v2", "bridge_data_v2", "datacol2_toykitchen7", "drawer_pnp", "01", "train")),
    (f"{ROOT}/numpy_256/bridge_data_v2/deepthought_folding_table/stack_blocks/21/val/out.npy",
     ("v2", "bridge_data_v2", "deepthought_folding_table", "stack_blocks", "21", "val")),
    (f"{ROOT}/numpy_256/rss/toykitchen2/pnp_sweep/203/train/out.npy",
     ("v2", "rss", "toykitchen2", "pnp_sweep", "203", "train")),
    (f"{ROOT}/numpy_256/icra/toykitchen1/put_pot_in_sink/2021-06-02_16-36-21/train/out.npy",
     ("v2", "icra", "toykitchen1", "put_pot_in_sink", "2021-06-02_16-36-21", "train")),
    (f"{ROOT}/scripted_numpy_256/scripted/tabletop/pick_cube/03/train/out.npy",
     ("v2", "scripted", "tabletop", "pick_cube", "03", "train")),
    # BridgeData V1: bridge_data_v1/<institution>/scene/task/split, no run folder.
    (f"{ROOT}/numpy_256/bridge_data_v1/berkeley/toykitchen6/put_corn_in_pot/train/out.npy",
     ("v1", "bridge_data_v1/berkeley", "toykitchen6", "put_corn_in_pot", "", "train")),
    (f"{ROOT}/numpy_256/bridge_data_v1/berkeley/toysink1_room8052/put_pan_into_sink/val/out.npy",
     ("v1", "bridge_data_v1/berkeley", "toysink1_room8052", "put_pan_into_sink", "", "val")),
    # Our simulator: V2's layout, the dataset's name in the run folder.
    ("/sim/bridge_data/numpy_256/ptr_sim/simkitchen0/put_the_cube_in_the_bin/prior/train/out.npy",
     ("v2", "ptr_sim", "simkitchen0", "put_the_cube_in_the_bin", "prior", "train")),
])
def test_parse_both_layouts(path, fields):
  assert _fields(parse_file_path(path)) == fields


def test_v1_scene_is_the_scene_folder_not_the_institution():
  """Counting folders from the end read V1's 'berkeley' as the scene: the held-out toykitchen6
  filter then kept every V1 toykitchen6 episode."""
  source = parse_file_path(f"{ROOT}/numpy_256/bridge_data_v1/berkeley/toykitchen6_room8052/"
                           "put_spoon/train/out.npy")
  assert normalize_scene(source.scene_folder) == "toykitchen6"
  assert source.task_folder == "put_spoon"


@pytest.mark.parametrize("path, reason", [
    ("/data/raw/toykitchen6/task/00/train/out.npy", "no scripted_numpy_256/ or numpy_256/"),
    ("/x/numpy_256/toykitchen6/task/train/out.npy", "expected 5 folders"),
    ("/x/numpy_256/bridge_data_v2/a/b/c/d/train/out.npy", "expected 5 folders"),
    # A V1 path with a run folder is in neither layout.
    ("/x/numpy_256/bridge_data_v1/berkeley/toysink3/put_cup/19/val/out.npy",
     "a bridge_data_v1 path needs 5 folders"),
])
def test_unknown_layouts_quote_the_path_and_the_known_layouts(path, reason):
  with pytest.raises(ValueError) as error:
    parse_file_path(path)
  message = str(error.value)
  assert f"file_path {path!r}" in message and reason in message
  assert "v2: '.../numpy_256/<collection>/<scene>/<task>/<run>/<split>/<file>" in message
  assert ("v1: '.../numpy_256/bridge_data_v1/<institution>/<scene>/<task>/<split>/<file>"
          in message)


def test_make_file_path_writes_both_layouts():
  v2 = make_file_path("sim", "kitchen_a", "put_cube_in_left_bin", "07", "val")
  assert v2 == "/sim/bridge_data/numpy_256/sim/kitchen_a/put_cube_in_left_bin/07/val/out.npy"
  assert _fields(parse_file_path(v2)) == ("v2", "sim", "kitchen_a", "put_cube_in_left_bin", "07",
                                          "val")
  v1 = make_file_path("bridge_data_v1/berkeley", "toykitchen1", "put_corn", None, "train")
  assert v1 == ("/sim/bridge_data/numpy_256/bridge_data_v1/berkeley/toykitchen1/put_corn/train/"
                "out.npy")
  assert _fields(parse_file_path(v1)) == ("v1", "bridge_data_v1/berkeley", "toykitchen1",
                                          "put_corn", "", "train")


@pytest.mark.parametrize("args, match", [
    (("bridge_data_v1/berkeley", "toykitchen1", "put_corn", "00"), "in no known layout"),
    (("bridge_data_v2", "toykitchen1", "put_corn", None), "in no known layout"),
    (("a/b", "toykitchen1", "put_corn", "00"), "in no known layout"),
    (("bridge_data_v2", "", "put_corn", "00"), "scene must be a non-empty path segment"),
    (("bridge_data_v2", "toykitchen1", "put/corn", "00"), "task must be a non-empty"),
])
def test_make_file_path_refuses_paths_in_no_layout(args, match):
  with pytest.raises(ValueError, match=match):
    make_file_path(*args)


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
  assert (normalize_task("Put the spoon in the pot.", "put_spoon_in_pot")
          == "put the spoon in the pot")
  assert normalize_task("  PUT  the   spoon\tin the pot ", "") == "put the spoon in the pot"
  assert normalize_task("", "put_spoon_in_pot") == "put spoon in pot"
  with pytest.raises(ValueError, match="empty"):
    normalize_task("", "")
