"""Figures of the simulated world (issues 3, 16): labelling and rendering time per object, the
projected full-build time, label counts, dataset size, the physics validation of labels, and the
same per-object times for generated household shapes (and the held-out set's load time).

    .venv/bin/python bench/bench_world.py                       # 5 val objects, 10 labels/class each
    .venv/bin/python bench/bench_world.py --objects 10 --per-class 20 --dataset datasets/random_urdfs_full
    .venv/bin/python bench/bench_world.py --objects 3 --household 26 --heldout --per-class 5  # + generated, held-out
    .venv/bin/python bench/bench_world.py --objects 0 --household 0 --scene-data datasets/mixed_v9  # scene store only

Times are CPU-bound, single-threaded, measured with a fresh cache and no geometry store (every mesh
decomposed here), then the held-out set again from the committed store; the projection assumes
the 2 workers each have a core of their own. Never pass/fail on time.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402


def use_store(env_var: str, folder: str | None) -> None:
    """Points a store's environment variable at `folder`, or (None) back at the committed evaluator/data one."""
    if folder is None:
        os.environ.pop(env_var, None)
    else:
        os.environ[env_var] = folder


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", type=int, default=5, help="val objects to time")
    ap.add_argument("--per-class", type=int, default=10, help="labels per class and object executed in physics")
    ap.add_argument("--dataset", default=None, help="also report counts and size of this built dataset")
    ap.add_argument(
        "--household", type=int, default=13, help="also time this many generated household shapes (13: one per family)"
    )
    ap.add_argument("--piles", type=int, default=5, help="clutter piles of household shapes dropped into the tray")
    ap.add_argument(
        "--heldout", action="store_true", help="also time loading the held-out set (decomposition of its meshes)"
    )
    ap.add_argument(
        "--scene-data", default=None, help="also time building the last --scene-count scenes of this built dataset"
    )
    ap.add_argument("--scene-count", type=int, default=20)
    args = ap.parse_args()
    os.environ["GDN_WORLD_CACHE"] = tempfile.mkdtemp(prefix="bench_world_")  # nothing cached: real cost
    committed_store = os.environ.pop("GDN_GEOMETRY_STORE", None)
    os.environ["GDN_GEOMETRY_STORE"] = tempfile.mkdtemp(prefix="bench_world_store_")  # none: decomposed here

    from evaluator.world import camera, objects, scene, shapes, sources
    from evaluator.world.build_dataset import N_VIEWS
    from evaluator.world.labels import LabelParams, cached_labels
    from evaluator.world.validate_labels import main as validate_main
    from model.seeding import object_seed

    def time_objects(chosen: list, label: str):
        """Loads, settles, labels and renders each spec; prints a line per object, returns the times."""
        t_load, t_scene, t_label, t_render, goods, bads = [], [], [], [], [], []
        for spec in chosen:
            t0 = time.process_time()
            model = objects.load_object(spec)
            t1 = time.process_time()
            s = object_seed(0, spec.name)
            sc = scene.make_single_object_scene(model, seed=s)
            pose = sc.pose(sc.bodies[0])
            t2 = time.process_time()
            labels = cached_labels(model, pose, LabelParams(seed=s))  # fresh cache: labelled now, reused below
            t3 = time.process_time()
            views = camera.views_around(pose[:3], N_VIEWS, seed=s)
            camera.render_views(sc.client, views, max_points_per_view=2048, seed=s)
            t4 = time.process_time()
            sc.close()
            t_load.append(t1 - t0), t_scene.append(t2 - t1), t_label.append(t3 - t2), t_render.append(t4 - t3)
            goods.append(labels.n_good), bads.append(labels.n_bad)
            print(
                f"  {label} {spec.name}: load {t1 - t0:.2f} s, scene {t2 - t1:.2f} s, label {t3 - t2:.2f} s "
                f"({labels.n_good} good, {labels.n_bad} bad), render {N_VIEWS} views {t4 - t3:.2f} s"
            )
        return t_load, t_scene, t_label, t_render, goods, bads

    if args.objects:  # 0: only the other sections
        specs = {s.name: s for s in objects.random_urdfs_objects()}
        names = objects.split_names("val")[: args.objects]
        t_load, t_scene, t_label, t_render, goods, bads = time_objects([specs[n] for n in names], "object")
        per_obj = np.mean(t_load) + np.mean(t_scene) + np.mean(t_label) + np.mean(t_render)
        print(
            f"labelling: {np.mean(t_label):.2f} s per object (CPU), median {np.median(t_label):.2f}, "
            f"max {np.max(t_label):.2f}"
        )
        print(f"rendering {N_VIEWS} views: {np.mean(t_render):.2f} s per object (CPU)")
        print(f"whole object (load + settle + label + render): {per_obj:.2f} s")
        print(f"projected full build, 1,000 objects, 2 workers: {1000 * per_obj / 2 / 60:.1f} min (goal <= 60 min)")
        print(
            f"labels per object over {len(names)} objects: good median {np.median(goods):.0f}, min {np.min(goods)}; "
            f"bad median {np.median(bads):.0f}, min {np.min(bads)}"
        )
    if args.dataset:
        d = Path(args.dataset)
        m = json.loads((d / "manifest.json").read_text())
        g = [o["n_good"] for o in m["objects"]]
        b = [o["n_bad"] for o in m["objects"]]
        size = sum(f.stat().st_size for f in d.rglob("*") if f.is_file())
        print(
            f"dataset {d}: {len(g)} objects, {len(m['failures'])} failures, complete={m['complete']}; good median "
            f"{np.median(g):.0f}, min {min(g)}; bad median {np.median(b):.0f}, min {min(b)}; "
            f"{size / 1e6:.1f} MB on disk ({size / max(len(g), 1) / 1e6:.2f} MB per object, "
            f"{size / max(len(g), 1) * 1000 / 1e9:.2f} GB projected for 1,000)"
        )
    if args.household:
        t0 = time.process_time()
        household = shapes.household_objects(args.household, seed=0)
        t_gen = (time.process_time() - t0) / len(household)
        hh = time_objects(household, "household")
        whole = t_gen + sum(np.mean(t) for t in hh[:4])
        against = f" ({whole / per_obj:.2f}x a random_urdfs object in this run)" if args.objects else ""
        print(
            f"household shapes ({len(household)}, seed 0): generate {t_gen:.2f} s, load {np.mean(hh[0]):.2f} s, "
            f"settle "
            f"{np.mean(hh[1]):.2f} s, label {np.mean(hh[2]):.2f} s, render {np.mean(hh[3]):.2f} s per object (CPU); "
            f"whole object {whole:.2f} s{against}; "
            f"good median {np.median(hh[4]):.0f}, min {np.min(hh[4])}"
        )
        models = [objects.load_object(spec) for spec in household]
        t_pile, t_placed, held = [], [], []
        for seed in range(args.piles):  # 7 household shapes dropped into the tray, as the clutter task does
            drawn = np.random.default_rng(seed).choice(len(models), size=min(7, len(models)), replace=False)
            chosen = [models[i] for i in drawn]
            t0 = time.process_time()
            sc = scene.make_clutter_scene(chosen, seed=seed)
            t_pile.append(time.process_time() - t0)
            held.append(sum(sc.in_tray(b) for b in sc.bodies) / len(sc.bodies))
            poses = np.array([sc.pose(b) for b in sc.bodies])
            sc.close()
            # The same pile from the scene store: its objects placed at their settled poses, nothing stepped.
            t0 = time.process_time()
            scene.placed_clutter_scene(chosen, poses, seed=seed).close()
            t_placed.append(time.process_time() - t0)
        if t_pile:
            print(
                f"clutter piles in the tray ({len(t_pile)} of 7 household shapes): {np.mean(t_pile):.2f} s per pile "
                f"(CPU), {100 * np.mean(held):.0f}% of the objects inside the tray; placed from stored poses "
                f"{np.mean(t_placed):.3f} s ({np.sum(t_pile) / np.sum(t_placed):.0f}x faster)"
            )
    if args.heldout:
        t_held = []
        for spec in sources.heldout_objects():
            t0 = time.process_time()
            objects.load_object(spec)
            t_held.append(time.process_time() - t0)
            print(f"  heldout {spec.name}: load (decomposition included) {t_held[-1]:.2f} s")
        print(
            f"held-out set: {len(t_held)} objects, load {np.mean(t_held):.2f} s per object, "
            f"max {np.max(t_held):.2f} s (once: cached)"
        )
        # A fresh machine with the committed geometry store: the same objects, nothing in the local cache.
        os.environ["GDN_WORLD_CACHE"] = tempfile.mkdtemp(prefix="bench_world_")
        use_store("GDN_GEOMETRY_STORE", committed_store)
        t_stored = []
        for spec in sources.heldout_objects():
            t0 = time.process_time()
            objects.load_object(spec)
            t_stored.append(time.process_time() - t0)
        print(
            f"held-out set from the geometry store, fresh cache: load {np.mean(t_stored):.2f} s per object, "
            f"max {np.max(t_stored):.2f} s ({np.sum(t_held) / np.sum(t_stored):.1f}x faster than decomposing)"
        )
    if args.scene_data:
        time_scenes(Path(args.scene_data), args.scene_count, committed_store)
    if args.objects:
        print("physics validation of labels (fresh labels of these objects):")
        validate_main(["--split", "val", "--limit", str(args.objects), "--per-class", str(args.per_class)])


def time_scenes(data: Path, count: int, committed_geometry: str | None) -> None:
    """Builds the last `count` scenes of a built dataset twice, settling their piles (no scene store) and
    placing them from the committed scene store; prints the CPU seconds a scene and whether the files agree."""
    from evaluator.world import objects, scene_dataset, sources

    use_store("GDN_GEOMETRY_STORE", committed_geometry)
    built = json.loads((data / "build_params.json").read_text())
    specs, _ = sources.select(json.loads((data / "manifest.json").read_text())["params"]["objects"], scale=None)
    jobs = []
    for path in sorted((data / "scenes").glob("scene_*.npz"))[-count:]:
        with np.load(path) as z:
            names = [str(n) for n in z["object_names"]]
        jobs.append((int(path.stem.split("_")[1]), [(specs[n], data / "objects" / f"{n}.npz") for n in names]))
    for _, members in jobs:  # objects loaded once first: a build's objects are cached by the time it makes scenes
        for spec, _ in members:
            objects.load_object(spec)
    committed_scenes = os.environ.pop("GDN_SCENE_STORE", None)
    times, files = {}, {}
    for label, store in (("settled", tempfile.mkdtemp(prefix="bench_world_scenes_")), ("stored", committed_scenes)):
        use_store("GDN_SCENE_STORE", store)
        out = Path(tempfile.mkdtemp(prefix="bench_world_built_"))
        (out / "scenes").mkdir()
        t0 = time.process_time()
        for index, members in jobs:
            res = scene_dataset.build_scene(index, members, str(out), built["params"], built["seed"])
            if "reason" in res:
                raise SystemExit(f"{res['name']}: {res['reason']}")
        times[label] = (time.process_time() - t0) / len(jobs)
        files[label] = out / "scenes"

    def labels_and_cloud(path: Path) -> tuple[np.ndarray, np.ndarray]:
        with np.load(path) as z:
            return z["grasp_good"], z["view_points"]

    same = all(
        all(map(np.array_equal, labels_and_cloud(f), labels_and_cloud(files["stored"] / f.name)))
        for f in sorted(files["settled"].glob("*.npz"))
    )
    print(
        f"clutter scenes of {data} ({len(jobs)}, objects cached): {times['settled']:.2f} s per scene settled, "
        f"{times['stored']:.2f} s from the scene store ({times['settled'] / times['stored']:.1f}x faster, CPU); "
        f"labels and clouds {'the same' if same else 'DIFFERENT'}"
    )


if __name__ == "__main__":
    main()
