"""The geometry store: a fresh machine takes an object's convex pieces from a committed bundle instead
of running CoACD again, and gets the same pieces; a changed mesh is decomposed anew."""

import numpy as np
import pytest
import trimesh

from evaluator.world import export_geometry, objects

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def test_a_fresh_machine_takes_the_pieces_from_the_store_and_a_changed_mesh_is_decomposed_anew(tmp_path, monkeypatch):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.annulus(r_min=0.02, r_max=0.03, height=0.04).export(meshes / "ring.obj")  # concave: CoACD
    trimesh.creation.box([0.03, 0.04, 0.05]).export(meshes / "box.obj")  # convex: its own hull
    monkeypatch.setenv("GDN_WORLD_CACHE", str(tmp_path / "cache_a"))
    monkeypatch.setenv("GDN_GEOMETRY_STORE", str(tmp_path / "empty"))
    first = {s.name: objects.load_object(s) for s in objects.folder_objects(meshes, scale=1.0)}
    assert len(first["ring"].parts) > 1
    store = tmp_path / "store"
    assert export_geometry.export(str(meshes), store / "g.npz", scale=1.0) == {"exported": 2, "broken": {}}

    # Elsewhere: the meshes in another folder (an entry is named by the mesh's bytes), an empty cache, and
    # neither CoACD nor the Monte Carlo mass properties at hand: the pieces, centre of mass and inertia must
    # all come from the store.
    moved = tmp_path / "elsewhere"
    meshes.rename(moved)
    monkeypatch.setenv("GDN_WORLD_CACHE", str(tmp_path / "cache_b"))
    monkeypatch.setenv("GDN_GEOMETRY_STORE", str(store))

    def forbidden(what):
        def call(*args):
            raise AssertionError(f"{what} ran")

        return call

    monkeypatch.setattr(objects, "_convex_parts", forbidden("CoACD"))
    monkeypatch.setattr(objects, "_mass_properties", forbidden("the Monte Carlo"))
    for spec in objects.folder_objects(moved, scale=1.0):
        again = objects.load_object(spec)
        assert len(again.parts) == len(first[spec.name].parts)
        for a, b in zip(first[spec.name].parts, again.parts):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(again.inertia, first[spec.name].inertia)
        assert objects.is_prepared(spec)  # and now in this machine's cache

    # Other bytes name another entry, and another cache file: a mesh edited in place (here to the same
    # file size) is decomposed anew, neither the store nor this machine's cache has it.
    trimesh.creation.annulus(r_min=0.02, r_max=0.031, height=0.04).export(moved / "ring.obj")
    ring = next(s for s in objects.folder_objects(moved, scale=1.0) if s.name == "ring")
    with pytest.raises(AssertionError, match="CoACD ran"):
        objects.load_object(ring)
