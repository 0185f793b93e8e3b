"""Replay clutter scenes of a results folder and say, for every executed grasp, what the records do not:
how far the grasp lay from the target's centre of mass when it was tried, the target's mass, the torque
its weight puts about the closing axis (what the pads' friction must resist: the twist of an off-centre
grasp), how far its own z axis leans from the vertical, how far the target turned and slid in the hand
during the lift, and, after a drop or an empty grasp, which bodies touch the target and whether one
rests on top of it.

    python scripts/replay_clutter.py --url http://127.0.0.1:8000 --out runs/headline/val [--scenes N]

The service must run the checkpoint the folder was made with (checked); the replay is the same run
(same seeds), so every attempt's outcome must equal the recorded one (checked, per scene). Prints one
line per attempt, the target's name among its notes, and, at the end, the median grasp-to-centre
distance by outcome.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pybullet as p

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from evaluator import clutter  # noqa: E402
from evaluator.grasping import worker_context  # noqa: E402
from evaluator.world.sim_gripper import SimGripper  # noqa: E402
from model.contact_normals import pad_alignment  # noqa: E402
from model.geometry import Grasps  # noqa: E402

ON_TOP = -0.5  # a contact whose normal (from the other body onto the target) points this far down: it rests on it


def in_hand(hand, target) -> tuple[np.ndarray, np.ndarray]:
    """The target's position and rotation in the hand's frame."""
    hp, hq = p.getBasePositionAndOrientation(hand.body, physicsClientId=hand.client)
    tp, tq = p.getBasePositionAndOrientation(target, physicsClientId=hand.client)
    ip, iq = p.invertTransform(hp, hq)
    rp, rq = p.multiplyTransforms(ip, iq, tp, tq)
    return np.array(rp), np.array(p.getMatrixFromQuaternion(rq)).reshape(3, 3)


def normal_cos(hand, finger: int) -> float | None:
    """How square one finger meets the target: the force-weighted |cos| between its contact normals and
    the closing axis (1: square on the pad, as a good label assumes; None: no contact)."""
    contacts = hand.contacts(finger, hand.target)
    if not contacts:
        return None
    force = np.array([c[9] for c in contacts])
    cos = np.abs(np.array([c[7] for c in contacts]) @ hand.closing)
    return round(float(force @ cos / force.sum()) if force.sum() > 0 else float(cos.mean()), 3)


def lift_watched(move_to, lifts: list):
    """SimGripper._move_to, also noting, for the lift (the one move made without contact checks), how far
    the target turned (degrees) and slid (mm) in the hand from its start to its end, and, at its start,
    the squeeze (N, summed normal force) each finger puts on the target and on other bodies, and how
    square each finger meets the target (`normal_cos`)."""

    def wrapped(hand, start, end, quat, speed, check_contacts):
        if check_contacts or hand.target is None:
            return move_to(hand, start, end, quat, speed, check_contacts)
        p0, r0 = in_hand(hand, hand.target)
        squeeze = {
            name: [round(sum(c[9] for c in hand.contacts(finger) if pick(c[2])), 2) for finger in hand.fingers]
            for name, pick in (("on_target", lambda b: b == hand.target), ("on_others", lambda b: b != hand.target))
        }
        square = [normal_cos(hand, finger) for finger in hand.fingers]
        out = move_to(hand, start, end, quat, speed, check_contacts)
        p1, r1 = in_hand(hand, hand.target)
        turn = np.degrees(np.arccos(np.clip((np.trace(r0.T @ r1) - 1) / 2, -1, 1)))
        lifts.append(
            {
                "lift_turn_deg": float(turn),
                "lift_slide_mm": float(1000 * np.linalg.norm(p1 - p0)),
                **{f"squeeze_{name}": v for name, v in squeeze.items()},
                "normal_cos": square,
            }
        )
        return out

    return wrapped


def measured(execute, notes: list, lifts: list):
    """SimGripper.execute, also noting each grasp's distance from the target's centre of mass, its mass, the
    torque of its weight about the closing axis, the lift's turn and slide (`lift_watched`), and what
    touches the target after a drop or an empty grasp."""

    def wrapped(hand, position, rotation, target):
        position, rotation = np.asarray(position, dtype=float), np.asarray(rotation, dtype=float).reshape(3, 3)
        # PyBullet reports a base's pose at its centre of mass (its inertial frame: the object frame)
        com, quat = p.getBasePositionAndOrientation(target, physicsClientId=hand.client)
        com, own_z = np.array(com), np.array(p.getMatrixFromQuaternion(quat)).reshape(3, 3)[:, 2]
        mass = p.getDynamicsInfo(target, -1, physicsClientId=hand.client)[0]
        lever = com - position
        closing = rotation[:, 1]
        note = {
            "com_distance": float(np.linalg.norm(lever)),
            "mass": mass,
            "closing_torque": float(abs(np.cross(lever, [0, 0, -9.81 * mass]) @ closing)),
            # its own z axis from the vertical: a generated shape's axis (a can's, a card's thickness)
            "own_z_tilt_deg": float(np.degrees(np.arccos(min(1.0, abs(own_z[2]))))),
        }
        if hand.cloud is not None:  # what the points alone say of the same contacts (model.contact_normals)
            grasp = Grasps(position[None], rotation[None], np.zeros(1), np.zeros(1))
            cos = pad_alignment(hand.cloud, grasp)[0]
            note["points_cos"] = [None if np.isnan(c) else round(float(c), 3) for c in cos]
        hand.target, hand.closing, start = target, closing, len(lifts)
        out = execute(hand, position, rotation, target)
        hand.target = None
        if len(lifts) > start:
            note.update(lifts[-1])
        if out.reason in ("dropped", "empty_grasp"):
            contacts = [c for c in p.getContactPoints(bodyA=target, physicsClientId=hand.client) if c[2] != hand.body]
            note["touching"] = sorted({c[2] for c in contacts})
            note["on_top"] = sorted({c[2] for c in contacts if c[7][2] < ON_TOP})
        notes.append({"reason": out.reason, **note})
        if hand.save is not None and hand.cloud is not None:
            np.savez_compressed(
                hand.save / f"{len(notes):05d}.npz",
                cloud=hand.cloud.astype(np.float32),
                position=position,
                rotation=rotation,
                notes=json.dumps(notes[-1]),
                request=json.dumps(hand.request),  # the /detect options (camera_position among them)
            )
        return out

    return wrapped


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", required=True)
    ap.add_argument("--out", type=Path, required=True, help="a results folder with a clutter run")
    ap.add_argument("--scenes", type=int, default=None, help="replay only the first N scenes")
    ap.add_argument(
        "--save",
        type=Path,
        default=None,
        help="also save each attempt's cloud, grasp, notes and /detect options here (one .npz each)",
    )
    args = ap.parse_args()
    run = json.loads((args.out / "run.json").read_text())["clutter"]
    records = {}
    for line in (args.out / "trials.jsonl").read_text().splitlines():
        r = json.loads(line)
        if r.get("task") == "clutter" and "attempts" in r:
            records[r["key"]] = r
    ctx = worker_context({**run, "url": args.url, "out": "/tmp/replay_clutter"})
    info = ctx["client"].model_info()
    if info.get("checkpoint_hash") != run["checkpoint_hash"]:
        raise SystemExit(f"the service runs {info.get('checkpoint_hash')}, the folder {run['checkpoint_hash']}")
    notes: list = []
    lifts: list = []
    SimGripper.target = SimGripper.cloud = SimGripper.request = None
    SimGripper.save = args.save
    if args.save is not None:
        args.save.mkdir(parents=True, exist_ok=True)
    detect = ctx["client"].detect

    def detect_noted(cloud, **kw):  # the cloud each grasp was chosen on, for `points_cos`, and how it was asked
        SimGripper.cloud, SimGripper.request = np.asarray(cloud), kw
        return detect(cloud, **kw)

    ctx["client"].detect = detect_noted
    SimGripper.execute = measured(SimGripper.execute, notes, lifts)
    SimGripper._move_to = lift_watched(SimGripper._move_to, lifts)
    distances = defaultdict(list)
    for key in sorted(records)[: args.scenes]:
        r = records[key]
        start = len(notes)
        out = clutter.run_trial(ctx, {k: r[k] for k in ("key", "index", "objects", "seed")})
        replayed, recorded = [a["reason"] for a in out["attempts"]], [a["reason"] for a in r["attempts"]]
        if replayed != recorded:
            raise SystemExit(f"{key}: the replay differs from the record ({replayed} against {recorded})")
        executed = [a for a in out["attempts"] if a.get("grasp_executed")]  # one note each, in order
        for note, attempt in zip(notes[start:], executed, strict=True):
            note["object"] = attempt["object"]
            distances[note["reason"]].append(note["com_distance"])
            print(key, json.dumps(note), flush=True)
    for reason, d in sorted(distances.items()):
        torque = [n["closing_torque"] for n in notes if n["reason"] == reason]
        print(
            f"{reason}: {len(d)} grasps, grasp-to-centre distance median {1000 * np.median(d):.0f} mm, "
            f"torque about the closing axis median {np.median(torque):.3f} N m"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
