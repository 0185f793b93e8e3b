"""Checkpoints: weights in safetensors, config.json, and a model card (JSON + markdown).

    DIR/model.safetensors   network weights and batch-norm buffers
    DIR/config.json         {"format": 1, "network": NetConfig, "gripper": GripperSpec}
    DIR/model_card.json     provenance and measurements (dataset hash, command, steps, wall time, AP)
    DIR/model_card.md       the same card for people
    DIR/train_state.*       optional: optimizer tensors (safetensors) and counters (JSON) to resume

Nothing here unpickles: safetensors and JSON only. Every file is written to a temporary name and
renamed, so an interrupted save leaves the previous checkpoint intact.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from .fileio import write_atomic, write_json_atomic, write_text_atomic
from .gripper import GripperSpec
from .network import GDN, NetConfig

FORMAT = 1
WEIGHTS = "model.safetensors"


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(directory, model: GDN, gripper: GripperSpec, card: dict) -> Path:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    write_atomic(directory / WEIGHTS, lambda p: save_file(state, str(p)))
    write_json_atomic(
        directory / "config.json", {"format": FORMAT, "network": model.config.to_dict(), "gripper": gripper.to_dict()}
    )
    write_card(directory, card)
    return directory


def write_card(directory, card: dict) -> None:
    directory = Path(directory)
    card = dict(card)
    weights = directory / WEIGHTS
    if weights.is_file():
        card["weights_sha256"] = file_sha256(weights)
    write_json_atomic(directory / "model_card.json", card)
    write_text_atomic(directory / "model_card.md", render_card(card))


def load_checkpoint(directory) -> tuple[GDN, GripperSpec, dict, str]:
    """(model in eval mode, gripper, model card, sha256 of the weights file)."""
    directory = Path(directory)
    for name in (WEIGHTS, "config.json"):
        if not (directory / name).is_file():
            raise ValueError(f"{directory} is not a checkpoint: {name} is missing")
    config = json.loads((directory / "config.json").read_text())
    if config.get("format") != FORMAT:
        raise ValueError(f"{directory}: checkpoint format {config.get('format')!r}, expected {FORMAT}")
    model = GDN(NetConfig.from_dict(config["network"]))
    model.load_state_dict(load_file(str(directory / WEIGHTS)))
    model.eval()
    card_path = directory / "model_card.json"
    card = json.loads(card_path.read_text()) if card_path.is_file() else {}
    return model, GripperSpec(**config["gripper"]), card, file_sha256(directory / WEIGHTS)


# --------------------------------------------------------------------------- training state


def save_train_state(directory, optimizer: torch.optim.Optimizer, counters: dict) -> None:
    directory = Path(directory)
    sd = optimizer.state_dict()
    tensors = {f"{i}.{k}": v.contiguous() for i, st in sd["state"].items() for k, v in st.items() if torch.is_tensor(v)}
    write_atomic(directory / "train_state.safetensors", lambda p: save_file(tensors, str(p)))
    write_json_atomic(directory / "train_state.json", {"counters": counters, "param_groups": sd["param_groups"]})


def load_train_state(directory, optimizer: torch.optim.Optimizer) -> dict | None:
    """Restore the optimizer; returns the counters, or None when there is no state to resume."""
    directory = Path(directory)
    if not (directory / "train_state.json").is_file():
        return None
    meta = json.loads((directory / "train_state.json").read_text())
    state: dict = {}
    for key, value in load_file(str(directory / "train_state.safetensors")).items():
        i, name = key.split(".", 1)
        state.setdefault(int(i), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    return meta["counters"]


# --------------------------------------------------------------------------- model card


ABLATION_COLUMNS = ["variant", "ap_h", "ap_e", "steps", "samples_seen", "wall_time_s", "switches", "failed"]
SIMULATION_COLUMNS = ["objects", "single_success", "clutter_completion", "clutter_grasp_success", "cleared"]


def markdown_table(rows: list[dict], columns: list[str]) -> str:
    def fmt(v):
        return f"{v:.3f}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)


def render_card(card: dict) -> str:
    out = [f"# Model card: {card.get('name', 'GDN')}", ""]
    if card.get("preliminary"):
        out += ["**PRELIMINARY**: " + card.get("preliminary_note", "trained briefly; not the shipped model."), ""]
    for note in card.get("notes", []):
        out.append(f"- {note}")
    out.append("")
    ds = card.get("dataset", {})
    out += [
        "## Provenance",
        "",
        f"- command: `{card.get('command', '')}`",
        f"- dataset: `{ds.get('path', '')}` (manifest sha256 `{ds.get('manifest_sha256', '')}`, "
        f"complete: {ds.get('complete')}, "
        f"{ds.get('train_objects', '?')} train objects, {ds.get('train_scenes', 0)} train clutter scenes, "
        f"{ds.get('val_objects', '?')} val objects)",
        f"- steps: {card.get('steps')}, epochs: {card.get('epochs')}, samples seen: {card.get('samples_seen')}, "
        f"wall time: {card.get('wall_time_s', 0):.0f} s, threads: {card.get('threads')}, "
        f"world size: {card.get('world_size', 1)}",
        f"- weights sha256: `{card.get('weights_sha256', '')}`",
        "",
    ]
    init = card.get("init")
    if init:
        out += ["Initialised from (the figures above count this run only; newest first):", ""]
        while init:
            out.append(
                f"- `{init.get('checkpoint')}` ({init.get('name')}, "
                f"weights sha256 `{str(init.get('weights_sha256'))[:12]}`, "
                f"{init.get('steps')} steps, {init.get('wall_time_s') or 0:.0f} s): `{init.get('command')}`"
            )
            init = init.get("init")
        out.append("")
    sessions = card.get("sessions", [])
    if len(sessions) > 1:
        out += [f"Trained in {len(sessions)} resumed sessions:", ""]
        out += [
            f"- steps {s.get('start_step')}-{s.get('end_step', '?')}: `{s.get('command')}` "
            f"on {s.get('dataset', {}).get('objects')} train objects "
            f"(manifest `{str(s.get('dataset', {}).get('manifest_sha256', ''))[:12]}`, "
            f"complete: {s.get('dataset', {}).get('complete')})"
            for s in sessions
        ]
        out.append("")
    out += [
        "## Network",
        "",
        "```json",
        json.dumps(card.get("network", {}), indent=None),
        "```",
        "",
    ]
    if card.get("config_justification"):
        out += [card["config_justification"], ""]
    if card.get("val"):
        v = card["val"]
        out += [
            "## Validation during training (5 views, 2048 points, top 10 after NMS)",
            "",
            f"AP_H {v.get('ap_h', 0):.3f}, AP_E {v.get('ap_e', 0):.3f} on {v.get('clouds')} clouds "
            f"(epoch {v.get('epoch')})",
            "",
        ]
    for key, title in (("evaluation", "Validation"), ("heldout", "Public held-out set")):
        ev = card.get(key)
        if not ev:
            continue
        cols = ["views", "points", "ap_h", "ap_e", "clouds"]
        out += [f"## {title} AP by number of views (2048 points)", "", markdown_table(ev.get("views", []), cols), ""]
        out += [f"## {title} AP by number of points (5 views)", "", markdown_table(ev.get("points", []), cols), ""]
        if ev.get("scenes"):
            out += [f"## {title} clutter scenes AP (2048 points)", "", markdown_table(ev["scenes"], cols), ""]
        if ev.get("note"):
            out += [ev["note"], ""]
    if card.get("simulation"):
        sim = card["simulation"]
        out += ["## Grasp success in simulation", "", markdown_table(sim.get("rows", []), SIMULATION_COLUMNS), ""]
        if sim.get("note"):
            out += [sim["note"], ""]
    ab = card.get("ablation")
    if ab:
        out += ["## Ablation (5 views, 2048 points)", "", markdown_table(ab.get("rows", []), ABLATION_COLUMNS), ""]
        if ab.get("note"):
            out += [ab["note"], ""]
    return "\n".join(out) + "\n"
