"""Object sets: where meshes come from, their train/val split, their geometry and PyBullet bodies.

An object is named by an `ObjectSpec` (name, mesh file, scale in metres per mesh unit, mass).
Sources:
- `random_urdfs_objects()`: PyBullet's bundled 1,000 procedurally generated objects (3-15 cm);
- `folder_objects(folder, scale=...)`: any folder of URDF, OBJ or STL files (users' own objects).
  A URDF brings its own mesh scale and mass; a bare OBJ/STL needs the scale stated explicitly.

The split is by object identity, 4:1, and committed in `evaluator/data/split.json` so it never
drifts (`split_names("train")`; regenerate with `python -m evaluator.world.objects --make-split`).

`load_object(spec)` turns a spec into an `ObjectModel` (the "object frame" is the mesh's axes
with the origin moved to the centre of mass, so a PyBullet base pose is the object pose):
- `mesh`: the full triangle mesh (trimesh), for labels and surface checks;
- `parts`: convex pieces for physics. Concave meshes are never handed to PyBullet as one convex
  hull: each connected component that is convex stays itself, a concave one is decomposed with
  CoACD; the pieces are cached as one multi-object OBJ, which PyBullet loads as a compound. CoACD
  takes seconds to minutes a mesh, so the pieces (and their mass properties) of the training set are
  also committed (the geometry store, evaluator/data/geometry; export_geometry writes its bundles): a
  fresh machine takes them from there, the same as the machine that made them.
- `sample_surface(n, seed)`: points and outward normals on the *outer* surface (faces hidden
  inside another component, as in random_urdfs' overlapping cubes, are not surface).
A mesh that cannot serve raises `BrokenMeshError` with the reason; the dataset builder records it.
"""

from __future__ import annotations

import hashlib
import json
import os
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pybullet as p
import trimesh

from model.fileio import savez_atomic, write_text_atomic

from . import physics
from .store import DATA_DIR, BundleStore

SPLIT_FILE = DATA_DIR / "split.json"
MESH_SUFFIXES = (".obj", ".stl")
GEOMETRY_VERSION = 1  # bump when the cached pieces would change
MIN_EXTENT, MAX_EXTENT = 0.005, 0.5  # metres: outside this the scale (units) is surely wrong
CONVEX_RATIO = 0.95  # a component whose volume is >= this share of its hull counts as convex
# Committed pieces and mass properties, named by geometry_entry: evaluator/data/geometry, or $GDN_GEOMETRY_STORE
GEOMETRY_STORE = BundleStore("GDN_GEOMETRY_STORE", "geometry")


class BrokenMeshError(ValueError):
    """The mesh cannot be used as an object; the message says why."""


@dataclass(frozen=True)
class ObjectSpec:
    name: str
    mesh_path: str
    scale: float  # metres per mesh unit
    mass: float = 0.1  # kg
    friction: float = physics.OBJECT_FRICTION
    broken: str = ""  # why this object cannot load (found while listing a folder); load_object raises it

    def to_dict(self) -> dict:
        d = asdict(self)
        if not d["broken"]:
            del d["broken"]  # a sound spec's key (content_key) stays what it was before this field existed
        return d

    def portable_dict(self) -> dict:
        """to_dict() with a mesh inside pybullet_data named relative to it ("pybullet_data:duck.obj"),
        as a run's records store it: the same object in any checkout's environment and on any node."""
        d = self.to_dict()
        root = pybullet_data_dir().resolve()
        mesh = Path(self.mesh_path).resolve()
        if mesh.is_relative_to(root):
            d["mesh_path"] = PYBULLET_DATA + mesh.relative_to(root).as_posix()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ObjectSpec:
        """The spec of to_dict() or portable_dict(), its mesh path local to this environment."""
        mesh = d["mesh_path"]
        if mesh.startswith(PYBULLET_DATA):
            mesh = str(pybullet_data_dir() / mesh.removeprefix(PYBULLET_DATA))
        return cls(**{**d, "mesh_path": mesh})


# --------------------------------------------------------------------------- object sets

PYBULLET_DATA = "pybullet_data:"  # a portable mesh path's prefix: relative to the installed pybullet_data


def pybullet_data_dir() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())


def random_urdfs_dir() -> Path:
    return pybullet_data_dir() / "random_urdfs"


def random_urdfs_objects() -> list[ObjectSpec]:
    """The 1,000 bundled random_urdfs objects, named by their folder ('000' ... '999')."""
    root = random_urdfs_dir()
    return [spec_from_urdf(u) for u in sorted(root.glob("*/*.urdf"))]


def spec_from_urdf(urdf: str | os.PathLike, name: str | None = None) -> ObjectSpec:
    """The first collision mesh of a URDF (its scale and the link's mass)."""
    urdf = Path(urdf)
    try:
        root = ET.parse(urdf).getroot()
    except (OSError, ET.ParseError) as e:
        raise BrokenMeshError(f"{urdf}: unreadable URDF ({e})") from e
    mesh = root.find(".//collision/geometry/mesh")
    if mesh is None:  # (an Element without children is falsy, so no `or` here)
        mesh = root.find(".//visual/geometry/mesh")
    if mesh is None or not mesh.get("filename"):
        raise BrokenMeshError(f"{urdf}: no collision or visual mesh")
    scale = [float(s) for s in (mesh.get("scale") or "1 1 1").split()]
    if len(set(scale)) != 1:
        raise BrokenMeshError(f"{urdf}: non-uniform mesh scale {scale} is not supported")
    mass_el = root.find(".//inertial/mass")
    mass = float(mass_el.get("value")) if mass_el is not None else 0.1
    fric_el = root.find(".//contact/lateral_friction")
    friction = float(fric_el.get("value")) if fric_el is not None else physics.OBJECT_FRICTION
    return ObjectSpec(name or urdf.stem, str(urdf.parent / mesh.get("filename")), scale[0], mass, friction)


def folder_objects(folder: str | os.PathLike, scale: float | None = None, mass: float = 0.1) -> list[ObjectSpec]:
    """Every URDF, OBJ and STL file in a folder (recursively), sorted by path.

    OBJ/STL files need `scale` (metres per mesh unit, e.g. 0.001 for millimetres); a mesh that a
    URDF in the same folder already names is taken once, through its URDF. A URDF that cannot be
    read is listed too, marked `broken`, so that one bad file fails its own object, not the set.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"object folder {folder} does not exist")
    specs, by_urdf = [], set()
    for urdf in sorted(folder.rglob("*.urdf")):
        name = str(urdf.relative_to(folder).with_suffix("")).replace(os.sep, "_")
        try:
            spec = spec_from_urdf(urdf, name=name)
        except BrokenMeshError as e:
            specs.append(ObjectSpec(name, str(urdf), 1.0, broken=str(e)))
            continue
        specs.append(spec)
        by_urdf.add(Path(spec.mesh_path).resolve())
    meshes = [m for m in sorted(folder.rglob("*")) if m.suffix.lower() in MESH_SUFFIXES and m.resolve() not in by_urdf]
    if meshes and scale is None:
        raise ValueError(
            f"{folder} holds bare meshes ({meshes[0].name}, ...): "
            "pass --scale (metres per mesh unit, e.g. 0.001 for mm)"
        )
    for m in meshes:
        specs.append(
            ObjectSpec(str(m.relative_to(folder).with_suffix("")).replace(os.sep, "_"), str(m), float(scale), mass)
        )
    if not specs:
        raise ValueError(f"{folder} holds no URDF, OBJ or STL files")
    return specs


# --------------------------------------------------------------------------- split


def make_split(names: list[str], seed: int = 0, val_fraction: float = 0.2) -> dict:
    """A 4:1 split by object identity: a seeded permutation, the last fifth is validation."""
    names = sorted(names)
    order = np.random.default_rng(seed).permutation(len(names))
    n_val = int(round(val_fraction * len(names)))
    val = sorted(names[i] for i in order[:n_val])
    train = sorted(names[i] for i in order[n_val:])
    return {
        "object_set": "pybullet_data/random_urdfs",
        "seed": seed,
        "val_fraction": val_fraction,
        "train": train,
        "val": val,
    }


def split_names(split: str, split_file: str | os.PathLike = SPLIT_FILE) -> list[str]:
    """Object names of 'train', 'val' or 'all' (train then val) from the committed split."""
    data = json.loads(Path(split_file).read_text())
    if split == "all":
        return data["train"] + data["val"]
    if split not in ("train", "val"):
        raise ValueError(f"split must be train, val or all, not {split!r}")
    return data[split]


def split_of(name: str, split_file: str | os.PathLike = SPLIT_FILE) -> str:
    data = json.loads(Path(split_file).read_text())
    return "val" if name in set(data["val"]) else "train"


# --------------------------------------------------------------------------- geometry


def cache_dir() -> Path:
    """Where derived geometry and labels are cached: $GDN_WORLD_CACHE or ~/.cache/gdn-grasp/world."""
    d = Path(os.environ.get("GDN_WORLD_CACHE", Path.home() / ".cache" / "gdn-grasp" / "world"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def content_key(spec: ObjectSpec) -> str:
    """A short hash naming everything derived from this spec: its name, the mesh file's bytes (not its path,
    so the same object on any machine, wherever its file lies, and a mesh edited in place is another),
    scale, mass and GEOMETRY_VERSION. It names the cached and stored pieces and labels."""
    path = Path(spec.mesh_path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None
    blob = json.dumps([spec.to_dict() | {"mesh_path": digest}, GEOMETRY_VERSION], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


PIECE_INFLATION = 0.001  # m: how much larger than its mesh a decomposition may be (ObjectModel.sample_surface)


@dataclass
class ObjectModel:
    spec: ObjectSpec
    mesh: trimesh.Trimesh  # object frame (origin at the centre of mass), metres
    parts: list[np.ndarray]  # vertices of convex pieces, object frame
    collision_file: str  # cached multi-object OBJ of the pieces
    visual_file: str  # cached OBJ of the full mesh in the object frame
    inertia: np.ndarray = field(default_factory=lambda: np.ones(3))  # principal-axis-free diagonal, kg m²

    @property
    def name(self) -> str:
        return self.spec.name

    def inside(self, points: np.ndarray, tol: float = 1e-4) -> np.ndarray:
        """(N,) bool: strictly inside some convex piece (by more than tol)."""
        points = np.asarray(points, dtype=np.float64)
        out = np.zeros(len(points), dtype=bool)
        for eq in self._equations():
            out |= np.all(points @ eq[:, :3].T + eq[:, 3] < -tol, axis=1)
        return out

    def _equations(self) -> list[np.ndarray]:
        if not hasattr(self, "_eqs"):
            self._eqs = [_hull_equations(v) for v in self.parts]
        return self._eqs

    def sample_surface(self, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """n points on the outer surface with outward unit normals, seeded (object frame)."""
        rng = np.random.default_rng(seed)
        pts, nrm = self._sample_outside(n, rng, tol=1e-4)
        if len(pts) == 0:
            # Every face lies a little inside the pieces: a decomposition a fraction of a millimetre
            # larger than the whole mesh (the held-out toy cylinder's, by 0.2-0.6 mm), not faces
            # hidden inside the object; so only then are points that shallow inside taken as surface.
            pts, nrm = self._sample_outside(n, rng, tol=PIECE_INFLATION)
        if len(pts) == 0:  # e.g. a mesh whose faces all lie deep inside its own convex pieces
            raise BrokenMeshError(f"{self.name}: no outer surface (every sampled point lies inside a convex piece)")
        return pts[:n], nrm[:n]

    def _sample_outside(self, n: int, rng: np.random.Generator, tol: float) -> tuple[np.ndarray, np.ndarray]:
        pts, nrm = np.zeros((0, 3)), np.zeros((0, 3))
        for _ in range(8):  # hidden faces are rejected, so draw until there are enough
            sp, fi = trimesh.sample.sample_surface(self.mesh, 2 * n, seed=int(rng.integers(2**31)))
            keep = ~self.inside(sp, tol)
            pts = np.concatenate([pts, sp[keep]])
            nrm = np.concatenate([nrm, self.mesh.face_normals[fi[keep]]])
            if len(pts) >= n:
                break
        return pts, nrm


def _hull_equations(vertices: np.ndarray) -> np.ndarray:
    """(F, 4) outward plane equations n·x + d = 0 of the convex hull of vertices."""
    from scipy.spatial import ConvexHull

    return ConvexHull(vertices).equations


def _parts_file(entry: str) -> Path:
    """The local cache's file of an entry's geometry (named as its store entry, geometry_entry)."""
    cdir = cache_dir() / "geometry"
    cdir.mkdir(parents=True, exist_ok=True)
    return cdir / f"{entry}.npz"


def geometry_entry(spec: ObjectSpec) -> str:
    """The name of a spec's geometry, in the local cache and the store: from the mesh's bytes (content_key)."""
    return f"{spec.name}-{content_key(spec)}"


def geometry_arrays(parts: list[np.ndarray], com: np.ndarray, inertia: np.ndarray) -> dict[str, np.ndarray]:
    """The arrays of a cache file or a store entry: p0, p1, ... (each piece's vertices as decomposed, before
    recentring), and the centre of mass and inertia of their union (_mass_properties)."""
    return {f"p{i}": v for i, v in enumerate(parts)} | {"com": com, "inertia": inertia}


def _cached_geometry(entry: str) -> tuple[list[np.ndarray], np.ndarray, np.ndarray] | None:
    """(pieces, com, inertia) from the local cache, else the geometry store (then cached), else None."""
    parts_file = _parts_file(entry)
    if parts_file.exists():
        with np.load(parts_file) as z:
            arrays = {k: z[k] for k in z.files}
    else:
        found = GEOMETRY_STORE.get(entry)
        if found is None:
            return None
        arrays = found[0]
        savez_atomic(parts_file, **arrays)
    names = sorted((k for k in arrays if k.startswith("p")), key=lambda k: int(k[1:]))
    return [np.asarray(arrays[k]) for k in names], arrays["com"], arrays["inertia"]


def stored_geometry_arrays(spec: ObjectSpec) -> dict[str, np.ndarray]:
    """A loaded spec's geometry as the store holds it (export_geometry); load_object(spec) first."""
    with np.load(_parts_file(geometry_entry(spec))) as z:
        return {k: z[k] for k in z.files}


def is_prepared(spec: ObjectSpec) -> bool:
    """The spec's convex pieces are cached: load_object is quick (no decomposition)."""
    return not spec.broken and _parts_file(geometry_entry(spec)).exists()


def load_object(spec: ObjectSpec) -> ObjectModel:
    """Loads, checks, recentres and decomposes a mesh (pieces and mass properties cached); raises BrokenMeshError."""
    if spec.broken:
        raise BrokenMeshError(spec.broken)
    path = Path(spec.mesh_path)
    if not path.is_file():
        raise BrokenMeshError(f"{spec.name}: mesh file {path} does not exist")
    if not (spec.scale > 0 and np.isfinite(spec.scale)):
        raise BrokenMeshError(f"{spec.name}: --scale must be a positive number, not {spec.scale}")
    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as e:  # trimesh raises many kinds on garbage input
        raise BrokenMeshError(f"{spec.name}: cannot read {path.name} ({type(e).__name__}: {e})") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise BrokenMeshError(f"{spec.name}: {path.name} holds no triangles")
    if not np.all(np.isfinite(mesh.vertices)):
        raise BrokenMeshError(f"{spec.name}: {path.name} has non-finite vertices")
    mesh.apply_scale(spec.scale)
    ext = mesh.extents
    if ext.max() > MAX_EXTENT or ext.min() < MIN_EXTENT * 0.2 or ext.max() < MIN_EXTENT:
        raise BrokenMeshError(
            f"{spec.name}: extents {np.round(ext, 4).tolist()} m are implausible; is --scale {spec.scale} right?"
        )

    entry = geometry_entry(spec)  # hashes the mesh file: once per load
    geometry = _cached_geometry(entry)
    if geometry is None:
        parts = _convex_parts(mesh, spec.name)
        # Centre of mass and inertia of the union of the pieces (overlaps counted once), seeded Monte Carlo.
        com, inertia = _mass_properties(parts, spec.mass, mesh.bounds)
        savez_atomic(_parts_file(entry), **geometry_arrays(parts, com, inertia))
    else:
        parts, com, inertia = geometry
    mesh.apply_translation(-com)
    parts = [v - com for v in parts]
    model = ObjectModel(spec, mesh, parts, "", "", inertia)
    cdir = _parts_file(entry).parent
    model.collision_file = _write_obj(cdir / f"{entry}-collision.obj", parts)
    model.visual_file = _write_obj(cdir / f"{entry}-visual.obj", [mesh.vertices], [mesh.faces])
    return model


def _convex_parts(mesh: trimesh.Trimesh, name: str) -> list[np.ndarray]:
    parts = []
    for comp in mesh.split(only_watertight=False):
        if len(comp.faces) < 4:
            continue
        hull = comp.convex_hull
        if comp.is_watertight and hull.volume > 0 and comp.volume >= CONVEX_RATIO * hull.volume:
            parts.append(np.asarray(hull.vertices))
            continue
        try:
            import coacd

            pieces = coacd.run_coacd(coacd.Mesh(comp.vertices, comp.faces), threshold=0.05, seed=0)
            parts.extend(np.asarray(v) for v, _ in pieces)
        except ImportError as e:
            raise BrokenMeshError(f"{name}: concave component needs CoACD (pip install gdn-grasp[eval])") from e
    if not parts:
        raise BrokenMeshError(f"{name}: no component with volume")
    return parts


def _mass_properties(
    parts: list[np.ndarray], mass: float, bounds: np.ndarray, n: int = 40000
) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    pts = rng.uniform(bounds[0], bounds[1], size=(n, 3))
    inside = np.zeros(n, dtype=bool)
    for v in parts:
        eq = _hull_equations(v)
        inside |= np.all(pts @ eq[:, :3].T + eq[:, 3] <= 0, axis=1)
    if inside.sum() < 100:
        raise BrokenMeshError("the mesh encloses (almost) no volume")
    q = pts[inside]
    com = q.mean(0)
    d = q - com
    inertia = mass * np.array(
        [
            np.mean(d[:, 1] ** 2 + d[:, 2] ** 2),
            np.mean(d[:, 0] ** 2 + d[:, 2] ** 2),
            np.mean(d[:, 0] ** 2 + d[:, 1] ** 2),
        ]
    )
    return com, inertia


def _write_obj(path: Path, vertex_sets: list[np.ndarray], face_sets: list[np.ndarray] | None = None) -> str:
    """One OBJ with an 'o' block per piece (PyBullet loads a multi-object OBJ as a compound)."""
    if path.exists():
        return str(path)
    lines, base = [], 1
    for i, v in enumerate(vertex_sets):
        f = face_sets[i] if face_sets is not None else trimesh.convex.convex_hull(v).faces
        lines.append(f"o part{i}")
        lines.extend(f"v {a:.7f} {b:.7f} {c:.7f}" for a, b, c in v)
        lines.extend(f"f {a + base} {b + base} {c + base}" for a, b, c in f)
        base += len(v)
    write_text_atomic(path, "\n".join(lines) + "\n")
    return str(path)


# --------------------------------------------------------------------------- PyBullet bodies


def spawn(client: int, model: ObjectModel, position=(0, 0, 0), orientation=(0, 0, 0, 1)) -> int:
    """A dynamic body of the object (compound of its convex pieces) at a pose; returns its id."""
    col = p.createCollisionShape(p.GEOM_MESH, fileName=model.collision_file, physicsClientId=client)
    vis = p.createVisualShape(
        p.GEOM_MESH, fileName=model.visual_file, rgbaColor=[0.8, 0.5, 0.2, 1], physicsClientId=client
    )
    if col < 0:
        raise BrokenMeshError(f"{model.name}: PyBullet could not build a collision shape")
    body = p.createMultiBody(model.spec.mass, col, vis, list(position), list(orientation), physicsClientId=client)
    p.changeDynamics(
        body,
        -1,
        lateralFriction=model.spec.friction,
        spinningFriction=physics.SPINNING_FRICTION,
        rollingFriction=physics.ROLLING_FRICTION,
        localInertiaDiagonal=list(model.inertia),
        physicsClientId=client,
    )
    return body


def main(argv: list[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser(description="Object sets: write the committed random_urdfs split")
    ap.add_argument("--make-split", action="store_true", help=f"(re)write {SPLIT_FILE}")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.make_split:
        split = make_split([s.name for s in random_urdfs_objects()], seed=args.seed)
        SPLIT_FILE.write_text(json.dumps(split, indent=1) + "\n")
        print(f"{SPLIT_FILE}: {len(split['train'])} train, {len(split['val'])} val")
    else:
        ap.print_help()


if __name__ == "__main__":
    main()
