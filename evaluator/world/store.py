"""Committed bundles of derived arrays, so that a fresh machine rebuilds without recomputing them.

    LABELS = BundleStore("GDN_LABEL_STORE", "labels")        # evaluator/data/labels/*.npz
    arrays, source = LABELS.get("household-0-00001-can-1a2b...")   # ({field: array}, "BUNDLE:ENTRY"), or None
    write_bundle(path, {entry: {field: array}})

A bundle is one compressed .npz whose arrays are named "ENTRY/FIELD"; a store is a folder of bundles
(committed under evaluator/data/, or the folder its environment variable names). An entry's name says
everything its arrays were derived from (its callers' keys), so an entry is never stale: a changed
input names another entry, which the store lacks.
"""

from __future__ import annotations

import argparse
import functools
import os
from pathlib import Path

import numpy as np

from model.fileio import savez_atomic

DATA_DIR = Path(__file__).resolve().parents[1] / "data"


class BundleStore:
    def __init__(self, env_var: str, folder: str):
        self.env_var, self.default = env_var, DATA_DIR / folder

    @property
    def folder(self) -> Path:
        return Path(os.environ.get(self.env_var, self.default))

    def get(self, entry: str) -> tuple[dict[str, np.ndarray], str] | None:
        """The entry's arrays and where they came from ("BUNDLE:ENTRY"), or None when no bundle holds it."""
        found = _index(str(self.folder)).get(entry)
        if found is None:
            return None
        bundle, fields = found
        with np.load(bundle) as z:
            return {f: z[f"{entry}/{f}"] for f in fields}, f"{bundle}:{entry}"


@functools.lru_cache(maxsize=8)
def _index(folder: str) -> dict[str, tuple[Path, tuple[str, ...]]]:
    """{entry: (its bundle, its fields)} over a folder's bundles; read once per process (bundles are only added)."""
    index: dict[str, tuple[Path, tuple[str, ...]]] = {}
    for bundle in sorted(Path(folder).glob("*.npz")):
        in_bundle: dict[str, list[str]] = {}
        with np.load(bundle) as z:
            for name in z.files:
                entry, _, field = name.partition("/")
                in_bundle.setdefault(entry, []).append(field)
        for entry, names in in_bundle.items():
            index.setdefault(entry, (bundle, tuple(names)))  # an entry in two bundles: the first by name
    return index


def write_bundle(path: Path, entries: dict[str, dict[str, np.ndarray]]) -> int:
    """Writes one bundle of `entries` ({entry: {field: array}}); returns how many entries it holds."""
    path.parent.mkdir(parents=True, exist_ok=True)
    savez_atomic(path, compressed=True, **{f"{e}/{f}": a for e, arrays in entries.items() for f, a in arrays.items()})
    return len(entries)


def dataset_export_parser(doc: str, folder: str) -> argparse.ArgumentParser:
    """The command line of an exporter of a built dataset's arrays into a bundle under evaluator/data/FOLDER."""
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument("--data", required=True, type=Path, help="a built dataset folder (its manifest.json)")
    ap.add_argument(
        "--out", required=True, type=Path, help=f"the bundle to write, e.g. evaluator/data/{folder}/NAME.npz"
    )
    ap.add_argument("--objects", default=None, help="the build's --objects (default: its manifest's)")
    return ap
