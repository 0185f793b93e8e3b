"""The simulated parallel-jaw gripper: a URDF generated from model.gripper.GripperSpec, and grasp execution.

    from evaluator.world.sim_gripper import SimGripper
    hand = SimGripper(client)                      # DEFAULT_GRIPPER; parked out of the way
    out = hand.execute(position, rotation, target_body)
    out.success, out.reason, out.lift_height       # reason "success" or why it failed

The URDF's base link is the grasp frame (x = approach, y = closing, origin at the centre of the
closing region, docs/conventions.md): palm box behind the closing region, two finger boxes on prismatic
joints along ±y, all sizes read from the one GripperSpec. The hand floats free, held by a fixed
constraint that is moved to drive it (gravity acts on it, the constraint force bounds it).

Execution: pre-grasp pose `backoff` behind the grasp along the approach axis, open at the maximum
opening -> straight approach -> close with `grip_force` -> lift `lift` (>= 10 cm) -> hold.
Any contact of the hand with anything (object, table, other objects) before closing is a failure.
Success: after the hold, the target is off the table by at least half the lift and still touches
both fingers.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import pybullet as p

from model.fileio import write_text_atomic
from model.geometry import matrix_to_quaternion
from model.gripper import DEFAULT_GRIPPER, PRE_GRASP_BACKOFF, GripperSpec

from . import physics
from .objects import cache_dir

PARK = (0.0, 0.0, 2.0)  # where the idle hand waits, far above the table


def gripper_urdf(spec: GripperSpec = DEFAULT_GRIPPER) -> str:
    """URDF text of the hand. Joint value q moves a finger q inwards (opening = max - 2q)."""
    w, d, t, h, pd = spec.max_opening, spec.finger_depth, spec.finger_thickness, spec.finger_height, spec.palm_depth

    def box(name, size, xyz, mass, com=None):
        geo = f'<geometry><box size="{size[0]:.6f} {size[1]:.6f} {size[2]:.6f}"/></geometry>'
        org = f'<origin xyz="{xyz[0]:.6f} {xyz[1]:.6f} {xyz[2]:.6f}"/>'
        c = xyz if com is None else com
        inertia = mass * (max(size) ** 2) / 6
        return (
            f'<link name="{name}"><inertial><origin xyz="{c[0]:.6f} {c[1]:.6f} {c[2]:.6f}"/><mass value="{mass}"/>'
            f'<inertia ixx="{inertia:.3e}" iyy="{inertia:.3e}" izz="{inertia:.3e}" ixy="0" ixz="0" iyz="0"/></inertial>'
            f"<visual>{org}{geo}</visual><collision>{org}{geo}</collision></link>"
        )

    def finger_joint(name, sign):
        return (
            f'<joint name="{name}_joint" type="prismatic"><parent link="palm"/><child link="{name}"/>'
            f'<origin xyz="0 0 0"/><axis xyz="0 {-sign} 0"/>'
            f'<limit lower="0" upper="{w / 2:.6f}" effort="1000" velocity="1"/></joint>'
        )

    return (
        '<?xml version="1.0"?><robot name="gdn_parallel_jaw">'
        # The palm's inertial origin is the grasp centre, so PyBullet's base pose (an inertial
        # frame) is exactly the grasp frame.
        + box("palm", (pd, w + 2 * t, h), (-d / 2 - pd / 2, 0, 0), 0.3, com=(0, 0, 0))
        + box("left_finger", (d, t, h), (0, w / 2 + t / 2, 0), 0.02)
        + box("right_finger", (d, t, h), (0, -w / 2 - t / 2, 0), 0.02)
        + finger_joint("left_finger", 1)
        + finger_joint("right_finger", -1)
        + "</robot>"
    )


def gripper_urdf_file(spec: GripperSpec = DEFAULT_GRIPPER) -> str:
    text = gripper_urdf(spec)
    path = cache_dir() / f"gripper-{hashlib.sha256(text.encode()).hexdigest()[:12]}.urdf"
    if not path.exists():
        write_text_atomic(path, text)
    return str(path)


@dataclass
class GraspOutcome:
    success: bool
    reason: str  # "success", "collision_at_pregrasp", "contact_before_closing", "empty_grasp", "dropped", "slipped"
    lift_height: float = 0.0  # how far the target rose, metres
    opening: float = 0.0  # finger opening at the end of closing, metres
    # a contact failure's contacts: (body, point on it in world coordinates) for each contact of the hand
    contacts: tuple[tuple[int, tuple[float, float, float]], ...] = ()
    # an empty grasp's: the bodies each finger rests on once closed (sorted; empty: that finger met nothing)
    closed_on: tuple[tuple[int, ...], tuple[int, ...]] | None = None

    @property
    def touched(self) -> tuple[int, ...]:
        """The bodies the hand touched before closing, sorted."""
        return tuple(sorted({body for body, _ in self.contacts}))

    @property
    def contact_points(self) -> tuple[tuple[float, float, float], ...]:
        return tuple(point for _, point in self.contacts)


@dataclass(frozen=True)
class ExecutionParams:
    backoff: float = PRE_GRASP_BACKOFF  # m, pre-grasp distance behind the grasp (the labeller checks the same path)
    approach_speed: float = 0.1  # m/s
    grip_force: float = physics.GRIP_FORCE  # N per finger (why this value: physics.py)
    close_speed: float = 0.1  # m/s per finger
    close_time: float = 1.0  # s
    lift: float = 0.15  # m (the issue asks >= 10 cm)
    lift_speed: float = 0.1  # m/s
    hold_time: float = 1.0  # s


class SimGripper:
    """One hand in a PyBullet client (DIRECT), driven through a fixed constraint."""

    def __init__(self, client: int, spec: GripperSpec = DEFAULT_GRIPPER, params: ExecutionParams = ExecutionParams()):
        self.client, self.spec, self.params = client, spec, params
        self.body = p.loadURDF(gripper_urdf_file(spec), PARK, useFixedBase=False, physicsClientId=client)
        self.fingers = [0, 1]  # joint indices: left (+y), right (-y)
        for link in (-1, 0, 1):
            p.changeDynamics(
                self.body,
                link,
                lateralFriction=physics.FINGER_FRICTION,
                spinningFriction=physics.SPINNING_FRICTION,
                physicsClientId=client,
            )
        self.constraint = p.createConstraint(
            self.body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], PARK, physicsClientId=client
        )
        self.park()

    # ----------------------------------------------------------------- low level

    def _hold_at(self, position, quaternion, max_force: float = 2000.0) -> None:
        p.changeConstraint(
            self.constraint,
            jointChildPivot=list(position),
            jointChildFrameOrientation=list(quaternion),
            maxForce=max_force,
            physicsClientId=self.client,
        )

    def _teleport(self, position, quaternion, q: float = 0.0) -> None:
        p.resetBasePositionAndOrientation(self.body, list(position), list(quaternion), physicsClientId=self.client)
        p.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        for j in self.fingers:
            p.resetJointState(self.body, j, q, 0.0, physicsClientId=self.client)
        self._hold_at(position, quaternion)
        self._command_fingers(q, force=200.0)

    def _command_fingers(self, q: float, force: float) -> None:
        for j in self.fingers:
            p.setJointMotorControl2(
                self.body,
                j,
                p.POSITION_CONTROL,
                targetPosition=q,
                force=force,
                maxVelocity=self.params.close_speed,
                physicsClientId=self.client,
            )

    def contacts(self, link: int | None = None, other: int | None = None) -> list:
        kw = {} if link is None else {"linkIndexA": link}
        if other is not None:
            kw["bodyB"] = other
        return p.getContactPoints(bodyA=self.body, physicsClientId=self.client, **kw)

    def opening(self) -> float:
        q = [p.getJointState(self.body, j, physicsClientId=self.client)[0] for j in self.fingers]
        return float(self.spec.max_opening - sum(q))

    def park(self) -> None:
        """Open and out of the way (2 m above the table)."""
        self._teleport(PARK, (0, 0, 0, 1))

    def _move_to(self, start: np.ndarray, end: np.ndarray, quat, speed: float, check_contacts: bool) -> tuple:
        """Drives the hand straight from start to end; when checking, it stops at the first contact
        and returns the contacts (`touching`; empty: the path was clear)."""
        n = max(1, int(np.ceil(np.linalg.norm(end - start) / speed / physics.TIME_STEP)))
        for i in range(1, n + 1):
            self._hold_at(start + (end - start) * i / n, quat)
            p.stepSimulation(physicsClientId=self.client)
            if check_contacts and (contacts := self.touching()):
                return contacts
        return ()

    def touching(self) -> tuple[tuple[int, tuple[float, float, float]], ...]:
        """The hand's contacts now: (other body, the contact point on it, world frame) for each."""
        return tuple((c[2], tuple(c[6])) for c in self.contacts())

    # ----------------------------------------------------------------- a grasp

    def execute(self, position, rotation, target: int) -> GraspOutcome:
        """Executes one grasp (world frame: centre, 3x3 rotation with columns approach, closing,
        approach x closing) on the target body; the hand is parked again afterwards."""
        position = np.asarray(position, dtype=np.float64).reshape(3)
        rotation = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
        if not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-4):
            raise ValueError("rotation must be orthonormal (columns approach, closing, approach x closing)")
        try:
            return self._execute(position, rotation, target)
        finally:
            self.park()

    def _execute(self, position: np.ndarray, rotation: np.ndarray, target: int) -> GraspOutcome:
        prm = self.params
        quat = matrix_to_quaternion(rotation)
        approach = rotation[:, 0]
        pre = position - prm.backoff * approach
        z0 = p.getBasePositionAndOrientation(target, physicsClientId=self.client)[0][2]
        self._teleport(pre, quat)
        p.performCollisionDetection(physicsClientId=self.client)
        if contacts := self.touching():
            return GraspOutcome(False, "collision_at_pregrasp", contacts=contacts)
        if contacts := self._move_to(pre, position, quat, prm.approach_speed, check_contacts=True):
            return GraspOutcome(False, "contact_before_closing", contacts=contacts)
        self._command_fingers(self.spec.max_opening / 2, force=prm.grip_force)
        physics.step(self.client, int(prm.close_time / physics.TIME_STEP))
        opening = self.opening()
        if not (self.contacts(0, target) and self.contacts(1, target)):
            on = tuple(tuple(sorted({c[2] for c in self.contacts(finger)})) for finger in (0, 1))
            return GraspOutcome(False, "empty_grasp", opening=opening, closed_on=on)
        self._move_to(position, position + np.array([0, 0, prm.lift]), quat, prm.lift_speed, check_contacts=False)
        physics.step(self.client, int(prm.hold_time / physics.TIME_STEP))
        lifted = p.getBasePositionAndOrientation(target, physicsClientId=self.client)[0][2] - z0
        held = bool(self.contacts(0, target) and self.contacts(1, target))
        if lifted < prm.lift / 2:
            return GraspOutcome(False, "dropped", lifted, self.opening())
        if not held:
            return GraspOutcome(False, "slipped", lifted, self.opening())
        return GraspOutcome(True, "success", lifted, self.opening())
