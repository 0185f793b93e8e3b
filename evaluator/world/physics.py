"""Pinned physics settings for every PyBullet world of the evaluator (one place, one truth).

Every scene, the dataset builder, the label validation and the evaluator tasks connect through
`connect()`, so a change of time step or friction here changes them all together.
"""

from __future__ import annotations

import pybullet as p

TIME_STEP = 1.0 / 240.0  # PyBullet's default; contacts of 1 cm fingers stay stable at this step
SOLVER_ITERATIONS = 150  # more than the default 50: stacked clutter and squeezed objects jitter less
GRAVITY = -9.81
# Friction coefficients (PyBullet multiplies the two bodies' values for a contact).
OBJECT_FRICTION = 1.0  # random_urdfs ship lateral_friction 1.0; user objects get the same
FINGER_FRICTION = 0.5  # object x finger = 0.5: the mu that a good grasp label must respect
TABLE_FRICTION = 0.8
SPINNING_FRICTION = 0.002  # a little torsional friction, as a finger pad has
ROLLING_FRICTION = 0.0001
SETTLE_STEPS_MAX = 2400  # 10 s of simulated time at most to come to rest
REST_SPEED = 1e-3  # m/s and rad/s below which a body counts as at rest


def connect() -> int:
    """A new DIRECT-mode (headless) PyBullet client with the pinned settings; returns its id."""
    client = p.connect(p.DIRECT)
    p.setTimeStep(TIME_STEP, physicsClientId=client)
    p.setGravity(0, 0, GRAVITY, physicsClientId=client)
    p.setPhysicsEngineParameter(numSolverIterations=SOLVER_ITERATIONS, deterministicOverlappingPairs=1, physicsClientId=client)
    return client


def disconnect(client: int) -> None:
    if p.isConnected(client):
        p.disconnect(client)


def step(client: int, n: int) -> None:
    for _ in range(int(n)):
        p.stepSimulation(physicsClientId=client)


def settle(client: int, bodies: list[int], max_steps: int = SETTLE_STEPS_MAX, check_every: int = 24) -> bool:
    """Steps until all bodies stay at rest for 3 checks in a row (or max_steps); True when they
    came to rest (one slow moment, as when tipping over an edge, is not rest)."""
    calm = 0
    for _ in range(0, max_steps, check_every):
        step(client, check_every)
        calm = calm + 1 if all(_at_rest(client, b) for b in bodies) else 0
        if calm >= 3:
            return True
    return False


def _at_rest(client: int, body: int) -> bool:
    lin, ang = p.getBaseVelocity(body, physicsClientId=client)
    return max(map(abs, lin)) < REST_SPEED and max(map(abs, ang)) < 10 * REST_SPEED
