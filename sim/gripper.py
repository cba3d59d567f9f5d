"""A floating Franka Panda hand (collision meshes from pybullet_data/franka_panda).

Gripper frame (CONVENTIONS.md): origin at the TCP, midway between the fingertips; x = closing
axis (the fingers move along +-x), z = approach axis (hand -> object), y = z x x. The hand's own
mesh frame has its fingers moving along y with the flange at the origin, so the URDF written
below places it rotated -90 deg about z and ``TCP_OFFSET`` behind the TCP.

The hand is "floating": a fixed constraint between world and hand is moved to drive it, which
lets the hand push and be pushed back like a real arm with a force limit (VGN's set-up).
pybullet places a base by its centre of mass, so the hand's COM sits at the TCP: then a body pose
*is* ``T_world_grasp``.
"""
from __future__ import annotations

import os
import tempfile

import numpy as np

from model.pose import Pose
# The hand's numbers live in planners.hand, shared with the planners and the service.
from planners.hand import FINGER_DEPTH, MAX_OPENING, TCP_OFFSET
from sim.world import DATA_PATH, Body, World, pose_to_pq

__all__ = ["Gripper", "MAX_OPENING", "FINGER_DEPTH", "TCP_OFFSET"]

_FINGER_JOINT_Z = 0.0584 - TCP_OFFSET  # finger joint origin in the TCP frame

_URDF = """<?xml version="1.0"?>
<robot name="panda_hand_floating">
  <link name="hand">
    <inertial><origin xyz="0 0 0"/><mass value="0.81"/>
      <inertia ixx="0.002" ixy="0" ixz="0" iyy="0.002" iyz="0" izz="0.002"/></inertial>
    <visual><origin xyz="0 0 {hand_z}" rpy="0 0 -1.5707963267948966"/>
      <geometry><mesh filename="{mesh}/visual/hand.obj"/></geometry></visual>
    <collision><origin xyz="0 0 {hand_z}" rpy="0 0 -1.5707963267948966"/>
      <geometry><mesh filename="{mesh}/collision/hand.obj"/></geometry></collision>
  </link>
  <link name="left_finger">
    <contact><lateral_friction value="1.0"/><spinning_friction value="1.0"/></contact>
    <inertial><origin xyz="0 0.01 0.02"/><mass value="0.1"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>
    <visual><geometry><mesh filename="{mesh}/visual/finger.obj"/></geometry></visual>
    <collision><geometry><mesh filename="{mesh}/collision/finger.obj"/></geometry></collision>
  </link>
  <link name="right_finger">
    <contact><lateral_friction value="1.0"/><spinning_friction value="1.0"/></contact>
    <inertial><origin xyz="0 -0.01 0.02"/><mass value="0.1"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>
    <visual><origin rpy="0 0 3.141592653589793"/>
      <geometry><mesh filename="{mesh}/visual/finger.obj"/></geometry></visual>
    <collision><origin rpy="0 0 3.141592653589793"/>
      <geometry><mesh filename="{mesh}/collision/finger.obj"/></geometry></collision>
  </link>
  <joint name="left_finger_joint" type="prismatic">
    <parent link="hand"/><child link="left_finger"/>
    <origin xyz="0 0 {finger_z}" rpy="0 0 -1.5707963267948966"/><axis xyz="0 1 0"/>
    <limit effort="40" lower="0.0" upper="0.04" velocity="0.2"/>
  </joint>
  <joint name="right_finger_joint" type="prismatic">
    <parent link="hand"/><child link="right_finger"/>
    <origin xyz="0 0 {finger_z}" rpy="0 0 -1.5707963267948966"/><axis xyz="0 -1 0"/>
    <limit effort="40" lower="0.0" upper="0.04" velocity="0.2"/>
  </joint>
</robot>
"""


def _urdf_path() -> str:
    """Write the hand URDF once per process (mesh paths are absolute, so it can live anywhere)."""
    path = os.path.join(tempfile.gettempdir(), f"equigq_panda_hand_{os.getuid()}.urdf")
    text = _URDF.format(mesh=os.path.join(DATA_PATH, "franka_panda", "meshes"), hand_z=-TCP_OFFSET,
                        hand_com=-TCP_OFFSET + 0.04, finger_z=_FINGER_JOINT_Z)
    if not os.path.exists(path) or open(path).read() != text:
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    return path


def _touches(contacts, min_force: float | None) -> bool:
    if min_force is None:
        return len(contacts) > 0
    return sum(c[9] for c in contacts) > min_force  # c[9]: normalForce


class Gripper:
    """``Gripper(world)`` loads the hand far above the workspace; ``reset(T_world_grasp)`` places it.

    ``force``: finger closing force (N per finger); ``hand_force``: the constraint's force limit."""

    def __init__(self, world: World, force: float = 40.0, hand_force: float = 300.0):
        self.world = world
        self.force, self.hand_force = float(force), float(hand_force)
        self.body: Body = world.load_urdf(_urdf_path(), Pose(np.eye(3), np.array([0.0, 0.0, 5.0])))
        p = world.p
        self.fingers = [self.body.joints["left_finger_joint"], self.body.joints["right_finger_joint"]]
        for j in [-1, *self.fingers]:
            p.changeDynamics(self.body.uid, j, lateralFriction=1.0, spinningFriction=1.0)
        self.constraint = p.createConstraint(self.body.uid, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0],
                                             [0, 0, 0], [0.0, 0.0, 5.0])
        self.T_world_tcp = Pose(np.eye(3), np.array([0.0, 0.0, 5.0]))
        self.set_width(MAX_OPENING)

    # -- kinematic placement -------------------------------------------------------------------
    def reset(self, T_world_grasp: Pose, width: float = MAX_OPENING) -> None:
        """Teleport the open hand to ``T_world_grasp`` (no physics step)."""
        pos, quat = pose_to_pq(T_world_grasp)  # once: placement and constraint share it
        self.body.set_pq(pos, quat)
        self.set_width(width)
        self.world.p.changeConstraint(self.constraint, pos, quat, maxForce=self.hand_force)
        self.T_world_tcp = T_world_grasp

    def set_width(self, width: float) -> None:
        if not (0.0 <= width <= MAX_OPENING + 1e-9):
            raise ValueError(f"width: expected [0, {MAX_OPENING}] m, got {width}")
        p = self.world.p
        for j in self.fingers:
            p.resetJointState(self.body.uid, j, width / 2, 0.0)
            p.setJointMotorControl2(self.body.uid, j, p.POSITION_CONTROL, targetPosition=width / 2, force=self.force)

    # -- queries --------------------------------------------------------------------------------
    @property
    def width(self) -> float:
        p = self.world.p
        return float(sum(p.getJointState(self.body.uid, j)[0] for j in self.fingers))

    def in_collision(self, bodies: list[Body] | None = None, margin: float = 0.0) -> bool:
        """Does the hand (at its current placement) touch or penetrate any of ``bodies`` (default:
        everything else in the world)? Pure geometry query, nothing is stepped."""
        others = bodies if bodies is not None else [b for b in self.world.bodies.values() if b.uid != self.body.uid]
        return any(len(self.world.p.getClosestPoints(self.body.uid, b.uid, margin)) > 0 for b in others)

    def touching(self, body: Body) -> bool:
        return len(self.world.p.getContactPoints(self.body.uid, body.uid)) > 0

    # -- motions (step the physics) ---------------------------------------------------------------
    def move_linear(self, T_target: Pose, speed: float = 0.5, abort_on_contact: bool = False,
                    min_force: float | None = None, record: list | None = None) -> bool:
        """Move the TCP in a straight line at ``speed`` m/s. Returns False when ``abort_on_contact``
        and the hand touched anything on the way (the motion stops there). What counts as a touch:
        ``min_force`` None, any contact point Bullet reports, which includes speculative points
        between surfaces still up to a few mm apart that carry no force; a number, contacts whose
        normal forces sum to more than ``min_force`` N (the hand pushes on something). ``record``: a
        list that gets (smallest signed distance m, summed normal force N) of every step with contacts."""
        if min_force is not None and min_force < 0:
            raise ValueError(f"min_force: expected >= 0 N or None, got {min_force}")
        start = self.T_world_tcp
        dist = float(np.linalg.norm(T_target.t - start.t))
        n = max(1, int(np.ceil(dist / (speed * self.world.time_step))))
        _, quat = pose_to_pq(T_target)  # once: the orientation is constant along the line
        # All waypoints at once (the same float operations as one at a time, so the same path):
        # per-step Pose objects and attribute lookups were a tenth of a trial's Python time.
        frac = np.arange(1, n + 1, dtype=np.float64)[:, None] / n
        path = (start.t + (T_target.t - start.t) * frac).tolist()
        change, step, contacts = self.world.p.changeConstraint, self.world.step, self.world.p.getContactPoints
        uid, cid, force = self.body.uid, self.constraint, self.hand_force
        for pos in path:
            change(cid, pos, quat, maxForce=force)
            step()
            if record is None and not abort_on_contact:
                continue
            cs = contacts(bodyA=uid)
            if record is not None and cs:
                record.append((min(c[8] for c in cs), sum(c[9] for c in cs)))
            if abort_on_contact and _touches(cs, min_force):
                self.T_world_tcp = Pose(T_target.R, np.asarray(pos))
                return False
        self.T_world_tcp = T_target
        return True

    def close(self, max_time: float = 0.6) -> float:
        """Close the fingers with ``force`` until they stop moving (or ``max_time`` s); returns width."""
        p = self.world.p
        for j in self.fingers:
            p.setJointMotorControl2(self.body.uid, j, p.POSITION_CONTROL, targetPosition=0.0, force=self.force,
                                    maxVelocity=0.2)
        steps, prev = int(max_time / self.world.time_step), self.width
        for i in range(steps):
            self.world.step()
            if i % 6 == 5:
                w = self.width
                if abs(prev - w) < 2e-4:  # stalled on the object or fully closed
                    break
                prev = w
        return self.width

    def open(self, max_time: float = 0.3) -> None:
        p = self.world.p
        for j in self.fingers:
            p.setJointMotorControl2(self.body.uid, j, p.POSITION_CONTROL, targetPosition=MAX_OPENING / 2,
                                    force=self.force)
        self.world.step(int(max_time / self.world.time_step))
