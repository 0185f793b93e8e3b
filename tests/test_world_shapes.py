"""The household shape generator, the named object sources and the held-out guard (issue 16)."""

import hashlib
import shutil
from argparse import Namespace
from pathlib import Path

import numpy as np
import pytest

from evaluator import single
from evaluator.world import objects, shapes, sources
from model.gripper import DEFAULT_GRIPPER

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

TWO_OF_EACH = range(2 * len(shapes.FAMILIES))


def test_same_seed_same_shapes_other_seed_other_shapes(tmp_path, monkeypatch):
    monkeypatch.setenv("GDN_WORLD_CACHE", str(tmp_path / "a"))
    a = shapes.household_objects(13, seed=4)
    monkeypatch.setenv("GDN_WORLD_CACHE", str(tmp_path / "b"))
    b = shapes.household_objects(13, seed=4)
    assert [s.name for s in a] == [s.name for s in b] and [s.mass for s in a] == [s.mass for s in b]
    for sa, sb in zip(a, b):
        assert Path(sa.mesh_path).read_bytes() == Path(sb.mesh_path).read_bytes()
    assert all(shapes.obj_text(shapes.make_shape(5, i).parts) != Path(a[i].mesh_path).read_text() for i in range(3))
    # A larger count keeps the objects a smaller one had.
    assert [s.name for s in shapes.household_objects(14, seed=4)[:13]] == [s.name for s in b]
    assert sorted({s.name.split("-")[-1] for s in a}) == sorted(shapes.FAMILIES)


# sha256 of the OBJ of shape i of seed 0, one of each default family: the shapes every committed label bundle
# and training set was built from. A change here would silently make a rebuild judge new objects.
DEFAULT_SHAPE_SHA256 = {
    "household-0-00000-box": "ad98fb2f393cdab83a8adb2d64200727473972a68177181950325be0c85eba70",
    "household-0-00001-can": "394f5619f745678d6ada6341e9eda8d4f17e9c100a0c4dbae36582038e7b2d15",
    "household-0-00002-roller": "fcb784696c4cc5b1728138dcade14d5b403b17c8ca1afa0a3b7d629f86a6a957",
    "household-0-00003-sphere": "29a5b006b010970316da5d28577ab6387b547d50c636bf2e43a3b85e3901b6ce",
    "household-0-00004-ellipsoid": "6b769a28c539a556974ba78befd42dc8118b8d894b037caac47e38438a23a6ce",
    "household-0-00005-cone": "6ea47a06be7ed3507633f1024ca02a89d47f4a7e26f612a2a0f7ab49928a4897",
    "household-0-00006-capsule": "a86d3711673888bd10d9b53163949a7434c1980b68f51b558a29f6901d9d8333",
    "household-0-00007-ring": "2cabdd46e6ad77536dc2ef91e4d325390f8aafc911c2d2dba6fb02390d876147",
    "household-0-00008-rod": "cdc4f09e5d633abdbdd9f714db9bb96e83abe842b8cd19505836de93f3adb975",
    "household-0-00009-flat": "d7743494e682aa91ffb3f3428335d90f612b785cdf07394fc5331de4ec210ab8",
    "household-0-00010-cup": "65c5af80ad7c075635061deed82313a6620515e44ebbcb6edaecdfe72c618f13",
    "household-0-00011-bowl": "5d2222dc84a4dedd1fadf0548e50ef993fa03fe0857f500d59ce86a21c1e6cb6",
    "household-0-00012-composite": "d7fd72ffc1baeb7b69a5c31c83670544d1c3544fbe150df975b95a88429d5040",
}


def test_the_default_shapes_keep_their_bytes(tmp_path, monkeypatch):
    monkeypatch.setenv("GDN_WORLD_CACHE", str(tmp_path))
    specs = shapes.household_objects(len(DEFAULT_SHAPE_SHA256), seed=0)
    written = {s.name: hashlib.sha256(Path(s.mesh_path).read_bytes()).hexdigest() for s in specs}
    assert written == DEFAULT_SHAPE_SHA256
    with pytest.raises(ValueError, match="unknown shape families \\['teapot'\\]"):
        shapes.make_shape(0, 0, "teapot")


def test_sizes_fit_the_hand_and_masses_come_from_realistic_densities():
    for i in TWO_OF_EACH:
        s = shapes.make_shape(0, i)
        ext = s.extents()
        assert ext[0] <= shapes.MAX_GRASP_WIDTH < DEFAULT_GRIPPER.max_opening - 0.01, (s.name, ext)
        assert ext[-1] <= shapes.MAX_EXTENT, (s.name, ext)
        assert shapes.MASS_RANGE[0] <= s.mass <= shapes.MASS_RANGE[1], (s.name, s.mass)
        lo, hi = shapes.DENSITY[s.family]
        assert lo <= s.density <= hi and s.mass == pytest.approx(s.density * s.volume)
    can = shapes.make_shape(0, 1)  # a closed cylinder: the Monte Carlo volume against the formula
    (r, _), h = can.parts[0].extents[:2] / 2, can.parts[0].extents[2]
    assert can.volume == pytest.approx(np.pi * r**2 * h, rel=0.03)


def test_a_named_family_set_is_its_own_and_leaves_the_default_set_as_it_was(tmp_path, monkeypatch):
    monkeypatch.setenv("GDN_WORLD_CACHE", str(tmp_path))
    default = shapes.household_objects(3, seed=0)
    tins = shapes.household_objects(6, seed=0, families=("tin",))
    assert [s.name for s in tins] == [f"household-0-{i:05d}-tin" for i in range(6)]
    assert shapes.household_objects(3, seed=0) == default  # its own folder and index: the default set is untouched
    assert all(Path(s.mesh_path).parent != Path(default[0].mesh_path).parent for s in tins)
    assert "tin" not in shapes.FAMILIES  # drawn by name only, so object i of the default rotation never changes
    for i in range(12):
        tin = shapes.make_shape(0, i, "tin")
        height, narrow, wide = np.sort(tin.parts[0].extents)  # axis-aligned: the section is along x, y
        assert height == pytest.approx(tin.parts[0].extents[2]) and height <= narrow <= shapes.MAX_GRASP_WIDTH
        assert narrow <= wide <= 0.13 and shapes.MASS_RANGE[0] <= tin.mass <= shapes.MASS_RANGE[1]
    for i in range(12):  # mugs: a cup's wall and base, always a handle, and a ceramic's weight
        mug = shapes.make_shape(0, i, "mug")
        assert len(mug.parts) == shapes.SEGMENTS + 1 + 8  # the wall's segments, the base, the handle's
        diameter = np.ptp(np.concatenate([m.vertices for m in mug.parts[: shapes.SEGMENTS]])[:, 1])
        assert 0.06 - 1e-3 <= diameter <= shapes.MAX_GRASP_WIDTH and 0.15 <= mug.mass <= shapes.MASS_RANGE[1]
    mixed = shapes.household_objects(4, seed=1, families=("tin", "cone"))
    assert [s.name.split("-")[-1] for s in mixed] == ["tin", "cone", "tin", "cone"]
    with pytest.raises(ValueError, match="unknown shape families \\['teapot'\\]"):
        shapes.household_objects(2, families=("teapot",))


@pytest.mark.parametrize("family", ["cup", "bowl", "ring"])
def test_concave_shapes_load_as_their_convex_pieces_with_the_cavity_open(family, tmp_path, monkeypatch):
    monkeypatch.setenv("GDN_WORLD_CACHE", str(tmp_path))
    index = shapes.FAMILIES.index(family)
    shape = shapes.make_shape(0, index)
    spec = shapes.household_objects(index + 1, seed=0)[index]
    model = objects.load_object(spec)
    assert len(model.parts) == len(shape.parts) > 1  # each piece found as itself: no CoACD ran
    # The cavity (a cup's or bowl's inside above its base, a ring's hole) is inside no piece.
    # The generator's frame has the axis at x = y = 0 and the bottom (a ring's mid-plane) at z = 0;
    # the model's frame is that frame moved to the centre of mass.
    com = shape.mesh().bounds[0] - model.mesh.bounds[0]
    probe = np.array([[0.0, 0.0, 0.0 if family == "ring" else 0.012]]) - com
    assert not model.inside(probe).any()
    assert model.inside(shape.parts[0].centroid[None] - com).all()  # and a wall piece is solid


def test_household_source_splits_by_name_stably():
    specs, split = sources.select("household:26:0")
    assert len(specs) == 26 and set(split["train"]) | set(split["val"]) == set(specs)
    assert not set(split["train"]) & set(split["val"]) and 2 <= len(split["val"]) <= 10
    small_specs, small = sources.select("household:13:0")
    assert set(small["val"]) == set(split["val"]) & set(small_specs)  # growing the count keeps each split
    with pytest.raises(ValueError, match="household:x"):
        sources.select("household:x")
    tins, tin_split = sources.select("household:10:0:tin")
    assert all(n.endswith("-tin") for n in tins) and set(tin_split["train"]) | set(tin_split["val"]) == set(tins)
    assert not set(tins) & set(specs)  # joinable with the default set: household:26+household:10:0:tin
    with pytest.raises(ValueError, match="household:4:0:teapot.*unknown shape families"):
        sources.select("household:4:0:teapot")
    with pytest.raises(ValueError, match="FAMILY"):
        sources.select("household:4:0:tin:1")


def test_random_urdfs_count_takes_the_first_names_with_their_committed_split():
    specs, split = sources.select("random_urdfs:40")
    assert sorted(specs) == [f"{i:03d}" for i in range(40)]
    full = {k: set(v) for k, v in sources.select("random_urdfs")[1].items()}
    assert all(set(split[k]) == full[k] & set(specs) for k in ("train", "val")) and split["val"]
    with pytest.raises(ValueError, match="random_urdfs:0"):
        sources.select("random_urdfs:0")


def test_heldout_set_is_val_only_and_the_builder_refuses_it_for_training(tmp_path):
    from evaluator import object_sets
    from evaluator.world.build_dataset import select_objects

    specs, split = sources.select("heldout")
    assert {"heldout_duck", "heldout_teddy", "heldout_lego"} <= set(specs) and split["train"] == []
    assert [s.name for s in object_sets.resolve("heldout")] == sorted(specs)

    def args(objects_value, split_name="all"):
        return Namespace(objects=objects_value, scale=0.05, split=split_name, limit=None)

    assert {k for _, k in select_objects(args("heldout"))} == {"val"}
    # A copy of the duck in a user's folder is the duck: refused as training data, by name.
    shutil.copy(objects.pybullet_data_dir() / "duck_vhacd.obj", tmp_path / "my_duck.obj")
    shapes.make_shape(0, 0).mesh().export(tmp_path / "box.obj")  # two objects: both in the train part
    train_only = args(str(tmp_path), "train")
    with pytest.raises(SystemExit, match=r"held-out set.*my_duck \(= heldout_duck"):
        select_objects(train_only)
    with pytest.raises(sources.HeldOutError):
        sources.refuse_heldout(sources.heldout_objects()[:1])
    sources.refuse_heldout(objects.random_urdfs_objects()[:50])  # random_urdfs pass


def test_a_runs_records_name_pybullet_data_meshes_relative_to_the_package(tmp_path):
    """A results folder stores its objects' specs; a held-out or random_urdfs mesh is named relative to
    pybullet_data, so a folder resumes from another checkout (another .venv) or on another node."""
    specs = single.params(
        Namespace(objects="heldout", scale=None, max_objects=None, top_k=10, clear_environment=False, clearance=None)
    )["objects"]
    duck = next(d for d in specs if d["name"] == "heldout_duck")
    assert duck["mesh_path"] == objects.PYBULLET_DATA + "duck_vhacd.obj"
    assert objects.ObjectSpec.from_dict(duck) == next(s for s in sources.heldout_objects() if s.name == "heldout_duck")
    # The same package reached through another path (a checkout whose .venv is a link) is recorded the same.
    (tmp_path / "other_venv").symlink_to(objects.pybullet_data_dir())
    linked = objects.ObjectSpec("heldout_duck", str(tmp_path / "other_venv" / "duck_vhacd.obj"), 0.05, 0.1)
    assert linked.portable_dict() == duck
    block = objects.random_urdfs_objects()[0]
    assert block.portable_dict()["mesh_path"] == objects.PYBULLET_DATA + "random_urdfs/000/000.obj"
    # A user's own mesh keeps its path.
    own = objects.ObjectSpec("mine", str(tmp_path / "mine.obj"), 1.0)
    assert own.portable_dict() == own.to_dict() and objects.ObjectSpec.from_dict(own.portable_dict()) == own


@pytest.mark.slow
def test_every_heldout_object_loads_hand_sized():
    """The held-out meshes load (decomposed where concave; ~25 s once, then cached) at sizes a
    98.6 mm hand can take."""
    for spec in sources.heldout_objects():
        model = objects.load_object(spec)
        assert 0.02 < model.mesh.extents.max() < 0.15 and model.mesh.extents.min() < shapes.MAX_GRASP_WIDTH, spec.name


def test_a_deleted_household_file_is_made_again(tmp_path, monkeypatch):
    monkeypatch.setenv("GDN_WORLD_CACHE", str(tmp_path))
    first = shapes.household_objects(3, seed=0)
    text = Path(first[1].mesh_path).read_text()
    Path(first[1].mesh_path).unlink()
    again = shapes.household_objects(3, seed=0)
    assert again == first and Path(again[1].mesh_path).read_text() == text
