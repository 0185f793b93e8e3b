"""Household-like shapes from a seed: the `household` object source (issue 16).

    from evaluator.world import shapes
    specs = shapes.household_objects(count=200, seed=0)   # ObjectSpecs, OBJ + URDF written once
    shape = shapes.make_shape(seed=0, index=7)           # one Shape: family, convex parts, mass

Families (`FAMILIES`, one after another by index, so every count holds them in equal shares):
boxes, standing cylinders (cans), lying cylinders (rollers), spheres, ellipsoids, cones, capsules,
rings, thin rods, flat objects (plates, cards, discs), cups (some with a handle), bowls, and
composites of two or three primitives (bottles, mallets, stacked blocks).

Families added since (`EXTRA_FAMILIES`) are not in that rotation, so that object i of a seed stays
the shape it always was; a set of them is asked for by name (`household_objects(families=...)`,
`--objects household:COUNT:SEED:tin`): tins, squat cylinders wider than tall with a round or oval
section (food tins, jars, pucks), a shape between the tall cans and the thin flat discs; mugs, cups
60-85 mm across with thick ceramic walls and always a handle, a few hundred grams where most cups
weigh tens.

Every shape is built from convex pieces directly: a ring is 16 tube segments, a cup is a base and
16 wall segments, a bowl the same with slanted walls. Neighbouring pieces overlap a little and
never share a vertex, so `objects.load_object` finds each piece as one convex component and needs
no decomposition (CoACD) at all.

Sizes: each shape has a width the 98.6 mm hand spans with a margin (`MAX_GRASP_WIDTH`) and no
extent beyond `MAX_EXTENT`. Mass = density x volume (of the union of the pieces), the density
drawn from the family's range of real household goods (packaging, filled cans, wood, ceramic,
plastic); a draw whose mass falls outside `MASS_RANGE` is drawn again. Object i depends only on
(seed, i), so a larger count keeps the objects a smaller one had.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from model.fileio import write_json_atomic, write_text_atomic

from . import physics
from .objects import ObjectSpec, cache_dir

SHAPES_VERSION = 1  # bump when a family's geometry changes (the cache folder is named by it)
FAMILIES = (
    "box",
    "can",
    "roller",
    "sphere",
    "ellipsoid",
    "cone",
    "capsule",
    "ring",
    "rod",
    "flat",
    "cup",
    "bowl",
    "composite",
)
EXTRA_FAMILIES = ("tin", "mug")
ALL_FAMILIES = FAMILIES + EXTRA_FAMILIES
MAX_GRASP_WIDTH = 0.085  # m: the smallest extent of every shape; the hand opens 98.6 mm
MAX_EXTENT = 0.20  # m: nothing longer (a long rod, a plate)
MASS_RANGE = (0.01, 0.40)  # kg: a pencil to a full can of soup
SEGMENTS = 16  # convex pieces around a ring, a cup's or a bowl's wall
OVERLAP = 0.002  # m (or its angle on a circle): neighbouring pieces overlap so they share no vertex
# Densities, kg/m3 (solid-equivalent: a box of cereal is mostly air).
DENSITY = {
    "box": (150, 700),  # cardboard packaging with contents .. solid wood
    "can": (400, 1000),  # empty .. full food and drink cans
    "roller": (300, 900),  # rolling pins, paper rolls, bottles lying
    "sphere": (100, 900),  # foam and tennis balls .. fruit
    "ellipsoid": (300, 1000),  # eggs, fruit, soap
    "cone": (200, 900),  # plastic funnels and toys .. wood
    "capsule": (300, 1000),  # pill bottles, deodorant sticks
    "ring": (500, 1400),  # rubber and plastic rings, tape rolls
    "rod": (500, 1200),  # pencils, markers, wooden dowels
    "flat": (300, 1200),  # cardboard .. plastic plates and discs
    "cup": (900, 2300),  # plastic .. ceramic walls
    "bowl": (900, 2300),
    "composite": (300, 1000),
    "tin": (250, 1100),  # tape without a core, pucks .. full food tins
    "mug": (1900, 2500),  # earthenware .. porcelain
}


@dataclass(frozen=True)
class Shape:
    name: str
    family: str
    parts: tuple  # trimesh.Trimesh convex pieces, metres
    density: float  # kg/m3
    volume: float  # m3, of the union of the parts
    mass: float  # kg

    def mesh(self) -> trimesh.Trimesh:
        return trimesh.util.concatenate(list(self.parts))

    def extents(self) -> np.ndarray:
        """Sorted extents of the shape's oriented bounding box, metres (smallest first)."""
        return np.sort(self.mesh().bounding_box_oriented.primitive.extents)


# --------------------------------------------------------------------------- pieces


def _convex(points) -> trimesh.Trimesh:
    return trimesh.convex.convex_hull(np.asarray(points, dtype=np.float64))


def _circle(radius: float, n: int = 24, z: float = 0.0) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([radius * np.cos(a), radius * np.sin(a), np.full(n, z)], 1)


def _cylinder(radius: float, height: float, z0: float = 0.0, aspect: float = 1.0) -> trimesh.Trimesh:
    """A cylinder along z; `aspect` < 1 squeezes its section along y into an ellipse."""
    section = [_circle(radius, 32, z) * [1.0, aspect, 1.0] for z in (z0, z0 + height)]
    return _convex(np.concatenate(section))


def _arc_sector(r_in: tuple, r_out: tuple, z: tuple, a0: float, a1: float, n: int = 4) -> trimesh.Trimesh:
    """A convex wall piece between angles a0..a1: radii (bottom, top) inside and outside, z (bottom, top)."""
    a = np.linspace(a0, a1, n)
    rings = [(r, h) for radii in (r_in, r_out) for r, h in zip(radii, z)]
    return _convex(np.concatenate([np.stack([r * np.cos(a), r * np.sin(a), np.full(n, h)], 1) for r, h in rings]))


def _wall(r_in: tuple, r_out: tuple, z: tuple, segments: int = SEGMENTS) -> list[trimesh.Trimesh]:
    """A round wall (a cup's, a bowl's) as `segments` convex pieces, each overlapping the next."""
    step = 2 * np.pi / segments
    overlap = OVERLAP / max(r_out)  # the overlap's angle at the rim
    return [_arc_sector(r_in, r_out, z, i * step - overlap, (i + 1) * step + overlap) for i in range(segments)]


def _torus(major: float, minor: float, segments: int = SEGMENTS, arc: float = 2 * np.pi) -> list[trimesh.Trimesh]:
    """A ring (or an arc of one, for a handle) around z as convex tube segments."""
    step, overlap = arc / segments, OVERLAP / major
    tube = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    r, z = major + minor * np.cos(tube), minor * np.sin(tube)
    pieces = []
    for i in range(segments):
        ends = [np.stack([r * np.cos(a), r * np.sin(a), z], 1) for a in (i * step - overlap, (i + 1) * step + overlap)]
        pieces.append(_convex(np.concatenate(ends)))
    return pieces


def _moved(mesh: trimesh.Trimesh, rotation=None, translation=(0, 0, 0)) -> trimesh.Trimesh:
    m = mesh.copy()
    if rotation is not None:
        T = np.eye(4)
        T[:3, :3] = rotation
        m.apply_transform(T)
    m.apply_translation(translation)
    return m


# --------------------------------------------------------------------------- families


def _family_parts(family: str, rng: np.random.Generator) -> list[trimesh.Trimesh]:
    u = rng.uniform
    if family == "box":
        dims = rng.permutation([u(0.02, 0.08), u(0.02, 0.12), u(0.02, 0.16)])
        return [trimesh.creation.box(dims)]
    if family == "can":  # standing: taller than wide
        r = u(0.02, 0.042)
        return [_cylinder(r, u(max(2.4 * r, 0.06), 0.16))]
    if family == "roller":  # lying: long, so it rests on its side (and rolls)
        r = u(0.012, 0.035)
        return [_cylinder(r, u(max(4 * r, 0.08), MAX_EXTENT))]
    if family == "sphere":
        return [trimesh.creation.icosphere(subdivisions=2, radius=u(0.02, 0.042))]
    if family == "ellipsoid":
        m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        a = u(0.018, 0.042)
        m.apply_scale([a, u(0.6, 1.0) * a, u(1.1, 1.8) * a])
        return [m]
    if family == "cone":
        return [trimesh.creation.cone(radius=u(0.02, 0.042), height=u(0.04, 0.14), sections=32)]
    if family == "capsule":
        return [trimesh.creation.capsule(height=u(0.02, 0.12), radius=u(0.012, 0.035), count=[16, 16])]
    if family == "ring":
        minor = u(0.005, 0.012)
        return _torus(u(minor + 0.012, MAX_GRASP_WIDTH / 2 - minor), minor)
    if family == "rod":
        r, length = u(0.004, 0.01), u(0.08, MAX_EXTENT)
        return [_cylinder(r, length) if rng.uniform() < 0.5 else trimesh.creation.box([2 * r, 2 * r, length])]
    if family == "flat":
        t = u(0.006, 0.025)
        if rng.uniform() < 0.4:  # a disc: coaster, lid, plate
            return [_cylinder(u(0.03, MAX_GRASP_WIDTH / 2), t)]
        return [trimesh.creation.box([u(0.04, MAX_GRASP_WIDTH), u(0.08, 0.16), t])]  # a card, a book, a tile
    if family == "cup":
        r, h, wall, base = u(0.025, 0.042), u(0.06, 0.12), u(0.003, 0.006), u(0.004, 0.008)
        handle = rng.uniform() < 0.5
        return _cup(r, h, wall, base, (0.004, 0.007) if handle else None, rng)
    if family == "mug":  # a cup with thick ceramic walls, always a handle: as heavy as a mug of the kitchen
        r, h, wall, base = u(0.03, MAX_GRASP_WIDTH / 2), u(0.07, 0.11), u(0.004, 0.007), u(0.006, 0.01)
        return _cup(r, h, wall, base, (0.005, 0.008), rng)
    if family == "bowl":
        r_top, h, wall = u(0.032, MAX_GRASP_WIDTH / 2), u(0.03, 0.06), u(0.003, 0.006)
        r_bottom = u(0.5, 0.75) * r_top
        parts = _wall((r_bottom - wall, r_top - wall), (r_bottom, r_top), (0.0, h))
        return parts + [_cylinder(r_bottom - wall + OVERLAP, u(0.004, 0.008))]
    if family == "composite":
        return _composite(rng)
    if family == "tin":  # squat: no taller than its narrow width, which the hand spans from above
        narrow = u(0.05, MAX_GRASP_WIDTH)
        wide = narrow if rng.uniform() < 0.5 else min(narrow * u(1.1, 1.6), 0.13)
        return [_cylinder(wide / 2, u(0.025, min(0.075, narrow)), aspect=narrow / wide)]
    raise AssertionError(f"shape family {family!r} is in ALL_FAMILIES but has no builder")


def _cup(r, h, wall, base, handle_minor, rng) -> list[trimesh.Trimesh]:
    """A wall of outer radius r and height h on a base; with handle_minor (a range of its tube's radius), a
    handle: half a ring on the +x side, its ends on the wall."""
    parts = _wall((r - wall, r - wall), (r, r), (0.0, h)) + [_cylinder(r - wall + OVERLAP, base)]
    if handle_minor is not None:
        minor = rng.uniform(*handle_minor)
        major = rng.uniform(0.018, max(0.0185, min(0.03, h / 2 - minor - 0.005)))
        upright = np.array([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]])  # the arc's ends (x) along z, its bulge (y) along x
        parts += [_moved(m, upright, (r - wall / 2, 0, h / 2)) for m in _torus(major, minor, segments=8, arc=np.pi)]
    return parts


def _composite(rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """Two or three primitives joined (each sunk OVERLAP into the one below): a bottle, a mallet,
    stacked blocks."""
    u = rng.uniform
    kind = rng.integers(3)
    if kind == 0:  # bottle: body, shoulder, neck
        r, h = u(0.022, 0.04), u(0.07, 0.13)
        neck_r, neck_h = u(0.008, 0.4 * r + 0.006), u(0.02, 0.04)
        shoulder = _convex(np.concatenate([_circle(r, 32, h - OVERLAP), _circle(neck_r, 32, h + u(0.01, 0.025))]))
        top = shoulder.bounds[1][2]
        return [_cylinder(r, h), shoulder, _cylinder(neck_r, neck_h, top - OVERLAP)]
    if kind == 1:  # mallet: a handle (rod) and a head (box or cylinder) across its end
        r, length = u(0.006, 0.012), u(0.08, 0.14)
        if rng.uniform() < 0.5:
            head = trimesh.creation.box([u(0.025, 0.05), u(0.025, 0.04), u(0.06, 0.1)])
        else:
            head_h = u(0.06, 0.1)
            head = _moved(_cylinder(u(0.015, 0.025), head_h), translation=(0, 0, -head_h / 2))
        hx = head.bounds[1][0] - head.bounds[0][0]
        handle = _moved(_cylinder(r, length), np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]]), (hx / 2 - OVERLAP, 0, 0))
        return [head, handle]
    # stacked blocks: two or three boxes, each smaller, resting on the one below, shifted a little
    parts, z = [], 0.0
    w = np.array([u(0.04, 0.08), u(0.03, 0.07)])
    for _ in range(rng.integers(2, 4)):
        h = u(0.015, 0.04)
        shift = rng.uniform(-0.25, 0.25, 2) * w
        parts.append(_moved(trimesh.creation.box([w[0], w[1], h]), translation=(shift[0], shift[1], z + h / 2)))
        z += h - OVERLAP
        w = w * u(0.6, 0.9, 2)
    return parts


# --------------------------------------------------------------------------- one shape, a set


def union_volume(parts, n: int = 40000) -> float:
    """Volume of the union of convex pieces (overlaps counted once): seeded Monte Carlo, ~1%."""
    lo = np.min([m.bounds[0] for m in parts], 0)
    hi = np.max([m.bounds[1] for m in parts], 0)
    pts = np.random.default_rng(0).uniform(lo, hi, size=(n, 3))
    inside = np.zeros(n, dtype=bool)
    for m in parts:
        eq = np.column_stack([m.face_normals, -np.einsum("ij,ij->i", m.face_normals, m.triangles[:, 0])])
        inside |= np.all(pts @ eq[:, :3].T + eq[:, 3] <= 0, axis=1)
    return float(inside.mean() * np.prod(hi - lo))


def check_families(families) -> None:
    """Raises ValueError naming every unknown family at once, and the known ones."""
    unknown = [f for f in families if f not in ALL_FAMILIES]
    if unknown:
        raise ValueError(f"household: unknown shape families {unknown}; known: {', '.join(ALL_FAMILIES)}")


def make_shape(seed: int, index: int, family: str | None = None) -> Shape:
    """Shape `index` of the household set of `seed` (its family: FAMILIES[index % 13] unless given)."""
    family = family or FAMILIES[index % len(FAMILIES)]
    check_families((family,))
    rng = np.random.default_rng([seed, index, ALL_FAMILIES.index(family)])
    for _ in range(100):  # redraw until size and mass are a household object's
        parts = _family_parts(family, rng)
        density = rng.uniform(*DENSITY[family])
        volume = union_volume(parts)
        shape = Shape(f"household-{seed}-{index:05d}-{family}", family, tuple(parts), density, volume, density * volume)
        ext = shape.extents()
        if ext[0] <= MAX_GRASP_WIDTH and ext[-1] <= MAX_EXTENT and MASS_RANGE[0] <= shape.mass <= MASS_RANGE[1]:
            return shape
    raise RuntimeError(f"no {family} within the size and mass limits after 100 draws (seed {seed}, index {index})")


def household_dir(seed: int, families: tuple[str, ...] | None = None) -> Path:
    named = f"-{'-'.join(families)}" if families else ""  # a set of named families has its own index
    return cache_dir() / "household" / f"v{SHAPES_VERSION}-seed{seed}{named}"


def obj_text(parts) -> str:
    """One OBJ with an 'o' block per convex piece, fixed formatting (same shape, same bytes)."""
    lines, base = [], 1
    for i, m in enumerate(parts):
        lines.append(f"o part{i}")
        lines.extend(f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in m.vertices)
        lines.extend(f"f {a + base} {b + base} {c + base}" for a, b, c in m.faces)
        base += len(m.vertices)
    return "\n".join(lines) + "\n"


def urdf_text(name: str, mesh_file: str, mass: float) -> str:
    """A URDF naming the mesh, the mass and the friction, so the folder also serves `--objects DIR`
    (load_object computes the inertia itself)."""
    geo = f'<geometry><mesh filename="{mesh_file}" scale="1 1 1"/></geometry>'
    return (
        f'<?xml version="1.0"?>\n<robot name="{name}"><link name="body">'
        f'<contact><lateral_friction value="{physics.OBJECT_FRICTION}"/></contact>'
        f'<inertial><mass value="{mass:.6f}"/>'
        '<inertia ixx="1e-4" iyy="1e-4" izz="1e-4" ixy="0" ixz="0" iyz="0"/></inertial>'
        f"<visual>{geo}</visual><collision>{geo}</collision></link></robot>\n"
    )


def household_objects(count: int, seed: int = 0, families: tuple[str, ...] | None = None) -> list[ObjectSpec]:
    """The first `count` household shapes of `seed` as ObjectSpecs (scale 1: the OBJs are in metres):
    of FAMILIES in turn, or of the named `families` in turn (shape i of family f is
    make_shape(seed, i, f), named by it, so it is not one of the default set's).

    Each is written once as NAME.obj + NAME.urdf under household_dir(seed, families), and listed in
    the folder's index.json (name, file, mass), so a later call only reads what is there (an entry
    whose files were deleted is made again)."""
    if count < 1:
        raise ValueError(f"household: the count must be positive, not {count}")
    check_families(families or ())
    families = tuple(families) if families else None
    folder = household_dir(seed, families)
    index_file = folder / "index.json"
    index = json.loads(index_file.read_text()) if index_file.exists() else []
    changed = False
    for i in range(count):
        obj = folder / index[i]["file"] if i < len(index) else None
        if obj is not None and obj.exists() and obj.with_suffix(".urdf").exists():
            continue
        shape = make_shape(seed, i, families[i % len(families)] if families else None)
        obj = folder / f"{shape.name}.obj"
        write_text_atomic(obj, obj_text(shape.parts))
        write_text_atomic(obj.with_suffix(".urdf"), urdf_text(shape.name, obj.name, shape.mass))
        entry = {"name": shape.name, "file": obj.name, "mass": round(shape.mass, 6)}
        index[i : i + 1] = [entry]
        changed = True
    if changed:
        write_json_atomic(index_file, index)
    return [ObjectSpec(e["name"], str(folder / e["file"]), 1.0, e["mass"]) for e in index[:count]]
