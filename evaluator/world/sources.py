"""Named object sources for `--objects`, the public held-out set, and the guard that keeps it out of training.

    from evaluator.world import sources
    specs, split = sources.select("random_urdfs+household:500")   # {name: ObjectSpec}, {"train": [...], "val": [...]}
    sources.refuse_heldout(train_specs)                             # HeldOutError if a held-out mesh is among them

An `--objects` value is one source or several joined with "+":
- `random_urdfs[:COUNT]`: PyBullet's 1,000 random_urdfs (or the first COUNT by name, 000 on), split
  by the committed split.json, so a larger COUNT keeps every object's split;
- `household[:COUNT[:SEED[:FAMILY,...]]]`: COUNT (default 500) generated household shapes of SEED
  (default 0) (evaluator.world.shapes), of every family in turn or of the named ones (`tin` and `mug`
  are only drawn by name); split 4:1 by a hash of each name, so a larger COUNT keeps every object's split;
- `heldout`: the public held-out set below, all of it "val": never trained on, always reported;
- anything else: a folder of URDF/OBJ/STL files (objects.folder_objects), split 4:1 (make_split).

The held-out set: pybullet_data's named meshes outside random_urdfs (duck, teddy, lego, mug,
bunny, domino, a toy cylinder), at the scales their URDFs give (for the bare bunny mesh, one that
makes it hand-sized), with the URDFs' masses except where one is implausible (the mug: 0.3 kg, not
1 kg). Where pybullet_data ships a convex decomposition beside a mesh (duck_vhacd, lego_vhacd,
mug_col) that one is loaded, so no CoACD runs on it. `refuse_heldout` compares mesh files (these
and their visual meshes) by content, so a copy of the duck in a user's folder is refused too.
"""

from __future__ import annotations

import hashlib
import os
from functools import lru_cache
from pathlib import Path

from . import objects, shapes

HOUSEHOLD_COUNT = 500  # `household` without a count
# name, mesh file in pybullet_data, metres per mesh unit, kg, other files of the same object (visual meshes)
HELDOUT = (
    ("heldout_duck", "duck_vhacd.obj", 0.05, 0.1, ("duck.obj",)),  # duck_vhacd.urdf: scale 0.05, 0.1 kg
    ("heldout_teddy", "teddy2_VHACD_CHs.obj", 0.1, 0.1, ()),  # teddy_vhacd.urdf
    ("heldout_lego", "lego/lego_vhacd.obj", 0.1, 0.1, ("lego/lego.obj",)),  # lego.urdf's scale
    ("heldout_mug", "objects/mug_col.obj", 1.0, 0.3, ("objects/mug.obj",)),  # a ceramic mug (mug.urdf says 1 kg)
    ("heldout_bunny", "bunny.obj", 0.05, 0.15, ()),  # bare mesh: 5 x 7 x 10 cm at 0.05
    ("heldout_domino", "domino/domino.obj", 1.0, 0.025, ()),  # domino.urdf
    ("heldout_toy_cylinder", "toys/cylinder.obj", 1.0, 0.1, ()),  # a shape-sorter piece
)


class HeldOutError(ValueError):
    """A held-out object was about to go into training; the message names it."""


def heldout_objects() -> list[objects.ObjectSpec]:
    root = objects.pybullet_data_dir()
    return [objects.ObjectSpec(name, str(root / mesh), scale, mass) for name, mesh, scale, mass, _ in HELDOUT]


@lru_cache(maxsize=1)
def _heldout_fingerprints() -> dict[str, str]:
    """sha256 of every held-out mesh file (collision and visual) -> the held-out object's name."""
    root = objects.pybullet_data_dir()
    return {_sha256(root / f): name for name, mesh, _, _, others in HELDOUT for f in (mesh, *others)}


@lru_cache(maxsize=4096)
def _sha256_cached(path: str, size: int, mtime: float) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _sha256(path: str | os.PathLike) -> str:
    st = Path(path).stat()
    return _sha256_cached(str(Path(path).resolve()), st.st_size, st.st_mtime)


def heldout_name(spec: objects.ObjectSpec) -> str | None:
    """The held-out object whose mesh this spec uses (by file content), or None."""
    path = Path(spec.mesh_path)
    if not path.is_file():
        return None
    return _heldout_fingerprints().get(_sha256(path))


def refuse_heldout(specs, purpose: str = "training") -> None:
    """Raises HeldOutError naming every spec whose mesh is one of the public held-out set."""
    hits = [(s, h) for s in specs if (h := heldout_name(s))]
    if hits:
        listed = ", ".join(f"{s.name} (= {h}, {Path(s.mesh_path).name})" for s, h in hits)
        raise HeldOutError(
            f"--objects: {len(hits)} object(s) of the public held-out set may not be used for "
            f"{purpose}: {listed}. They are for evaluation only "
            "(--objects heldout builds them as 'val')."
        )


def _count(text: str, default: int, name: str) -> int:
    fields = text.split(":")[1:]
    try:
        count = int(fields[0]) if fields and fields[0] else default
        if len(fields) > 1 or count < 1:
            raise ValueError
    except ValueError:
        raise ValueError(f"--objects {text!r}: expected {name}[:COUNT] with a positive integer") from None
    return count


def _household(text: str) -> tuple[dict, dict]:
    fields = text.split(":")[1:]
    try:
        count = int(fields[0]) if fields and fields[0] else HOUSEHOLD_COUNT
        seed = int(fields[1]) if len(fields) > 1 and fields[1] else 0
        families = tuple(fields[2].split(",")) if len(fields) > 2 else None
        if len(fields) > 3 or (families is not None and not all(families)):
            raise ValueError
    except ValueError:
        raise ValueError(
            f"--objects {text!r}: expected household[:COUNT[:SEED[:FAMILY,...]]] with integers and family names"
        ) from None
    try:
        specs = {s.name: s for s in shapes.household_objects(count, seed, families)}
    except ValueError as e:
        raise ValueError(f"--objects {text!r}: {e}") from None
    val = [n for n in specs if int(hashlib.sha256(n.encode()).hexdigest(), 16) % 5 == 0]
    return specs, {"train": [n for n in specs if n not in set(val)], "val": val}


def is_named(text: str) -> bool:
    """True for an `--objects` value made of named sources (an existing folder is a folder)."""
    names = [part.split(":")[0] for part in str(text).split("+")]
    return not Path(str(text)).is_dir() and all(n in ("random_urdfs", "household", "heldout") for n in names)


def _one(text: str, scale: float | None) -> tuple[dict, dict]:
    name = text.split(":")[0]
    if name == "random_urdfs":
        specs = {s.name: s for s in sorted(objects.random_urdfs_objects(), key=lambda s: s.name)}
        specs = dict(list(specs.items())[: _count(text, len(specs), "random_urdfs")])
        split = {k: [n for n in objects.split_names(k) if n in specs] for k in ("train", "val")}
        return specs, split
    if name == "household":
        return _household(text)
    if name == "heldout":
        specs = {s.name: s for s in heldout_objects()}
        return specs, {"train": [], "val": sorted(specs)}
    specs = {s.name: s for s in objects.folder_objects(text, scale=scale)}
    made = objects.make_split(list(specs), seed=0)
    return specs, {"train": made["train"], "val": made["val"]}


def select(text: str, scale: float | None = None) -> tuple[dict[str, objects.ObjectSpec], dict[str, list[str]]]:
    """({name: spec}, {"train": names, "val": names}) of an `--objects` value (see the module doc).

    A folder is taken whole even if its path holds a "+"; two sources with one object name raise."""
    parts = [str(text)] if Path(str(text)).is_dir() else str(text).split("+")
    specs, split = {}, {"train": [], "val": []}
    for part in parts:
        s, sp = _one(part, scale)
        clash = set(specs) & set(s)
        if clash:
            raise ValueError(
                f"--objects {text!r}: {part!r} repeats object names already selected ({sorted(clash)[:3]}, ...)"
            )
        specs.update(s)
        for k in split:
            split[k] += sp[k]
    return specs, split
