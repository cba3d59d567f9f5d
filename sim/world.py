"""The physics world: one ``BulletClient`` per ``World`` and thin wrappers around what lives in it.

Every pybullet call in ``sim/`` goes through ``World.p`` (a ``pybullet_utils.bullet_client``), so
several worlds can live in one process (the data generator runs one per worker) and no global
pybullet state leaks between tests.

Frames: the world frame has +Z up, the table top is the plane z = 0. Poses are ``model.pose.Pose``
(gripper/body frame -> world); pybullet quaternions are (x, y, z, w) like ours.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import pybullet
import pybullet_data
from pybullet_utils import bullet_client

from model.pose import Pose, matrix_to_quat, quat_to_matrix

__all__ = ["World", "Body", "Camera", "CameraSpec", "CameraData", "DATA_PATH", "TIME_STEP"]

DATA_PATH = pybullet_data.getDataPath()
#: 240 Hz is Bullet's default and the step its contact parameters are tuned for.
TIME_STEP = 1.0 / 240.0


def pose_to_pq(pose: Pose) -> tuple[list[float], list[float]]:
    return [float(v) for v in pose.t], [float(v) for v in matrix_to_quat(pose.R)[0]]


def pq_to_pose(pos, quat) -> Pose:
    return Pose(quat_to_matrix(np.asarray(quat, dtype=np.float64))[0], np.asarray(pos, dtype=np.float64))


class World:
    """Owns one physics client. ``gui=False`` (DIRECT) is the default: no display is needed."""

    def __init__(self, gui: bool = False, time_step: float = TIME_STEP, solver_iterations: int = 50):
        if not (0.0 < time_step <= 0.02):
            raise ValueError(f"time_step: expected (0, 0.02] s, got {time_step}")
        self.p = bullet_client.BulletClient(connection_mode=pybullet.GUI if gui else pybullet.DIRECT)
        self.p.setAdditionalSearchPath(DATA_PATH)
        self.time_step = float(time_step)
        self.solver_iterations = int(solver_iterations)
        self.bodies: dict[int, Body] = {}
        self.sim_time = 0.0
        self.reset()

    def reset(self) -> None:
        """Empty the world: only gravity and the engine parameters survive."""
        self.p.resetSimulation()
        self.p.setGravity(0.0, 0.0, -9.81)
        self.p.setPhysicsEngineParameter(fixedTimeStep=self.time_step, numSolverIterations=self.solver_iterations,
                                         deterministicOverlappingPairs=1)
        self.bodies = {}
        self.sim_time = 0.0

    def close(self) -> None:
        try:
            self.p.disconnect()
        except pybullet.error:  # already disconnected
            pass

    def __enter__(self) -> "World":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- bodies --------------------------------------------------------------------------------
    def load_urdf(self, path: str, pose: Pose | None = None, scale: float = 1.0, fixed: bool = False) -> "Body":
        pose = pose or Pose(np.eye(3), np.zeros(3))
        pos, quat = pose_to_pq(pose)
        uid = self.p.loadURDF(str(path), pos, quat, globalScaling=float(scale), useFixedBase=bool(fixed))
        body = Body(self, uid, str(path), float(scale))
        self.bodies[uid] = body
        return body

    def add_table(self) -> "Body":
        """The table is the infinite plane z = 0 (pybullet_data/plane.urdf)."""
        return self.load_urdf("plane.urdf", fixed=True)

    def remove_body(self, body: "Body") -> None:
        self.p.removeBody(body.uid)
        self.bodies.pop(body.uid, None)

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.p.stepSimulation()
        self.sim_time += n * self.time_step

    def save_state(self) -> int:
        return self.p.saveState()

    def restore_state(self, state_id: int) -> None:
        self.p.restoreState(stateId=state_id)

    def contacts(self, a: "Body", b: "Body | None" = None, distance: float = 0.0) -> list:
        """Closest-point pairs between ``a`` and ``b`` (or everything) within ``distance`` metres;
        does not step the simulation, so it is safe as a collision query."""
        if b is None:
            return [c for other in self.bodies.values() if other.uid != a.uid
                    for c in self.p.getClosestPoints(a.uid, other.uid, distance)]
        return list(self.p.getClosestPoints(a.uid, b.uid, distance))

    def ray_test_batch(self, starts: np.ndarray, ends: np.ndarray) -> list:
        """(N,3), (N,3) world-frame segments -> pybullet hit tuples (uid, link, fraction, pos, normal)."""
        out: list = []
        starts, ends = np.asarray(starts, dtype=np.float64), np.asarray(ends, dtype=np.float64)
        # pybullet caps one batch at MAX_RAY_INTERSECTION_BATCH_SIZE (16384).
        for i in range(0, len(starts), 16000):
            out.extend(self.p.rayTestBatch(starts[i:i + 16000].tolist(), ends[i:i + 16000].tolist()))
        return out


class Body:
    """A loaded multibody; pose and dynamics refer to its base link."""

    def __init__(self, world: World, uid: int, path: str, scale: float):
        self.world, self.uid, self.path, self.scale = world, uid, path, scale
        p = world.p
        self.joints = {p.getJointInfo(uid, j)[1].decode(): j for j in range(p.getNumJoints(uid))}

    @property
    def pose(self) -> Pose:
        return pq_to_pose(*self.world.p.getBasePositionAndOrientation(self.uid))

    def set_pose(self, pose: Pose) -> None:
        pos, quat = pose_to_pq(pose)
        self.world.p.resetBasePositionAndOrientation(self.uid, pos, quat)
        self.world.p.resetBaseVelocity(self.uid, [0, 0, 0], [0, 0, 0])

    def pos_quat(self) -> tuple[np.ndarray, np.ndarray]:
        pos, quat = self.world.p.getBasePositionAndOrientation(self.uid)
        return np.asarray(pos, dtype=np.float64), np.asarray(quat, dtype=np.float64)

    def velocity(self) -> tuple[np.ndarray, np.ndarray]:
        lin, ang = self.world.p.getBaseVelocity(self.uid)
        return np.asarray(lin), np.asarray(ang)

    def aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """World-frame (lower, upper) over all links."""
        p = self.world.p
        lo, hi = (np.asarray(v) for v in p.getAABB(self.uid, -1))
        for j in range(p.getNumJoints(self.uid)):
            l2, h2 = (np.asarray(v) for v in p.getAABB(self.uid, j))
            lo, hi = np.minimum(lo, l2), np.maximum(hi, h2)
        return lo, hi

    def dynamics(self) -> dict:
        info = self.world.p.getDynamicsInfo(self.uid, -1)
        return {"mass": info[0], "lateral_friction": info[1], "spinning_friction": info[7]}

    def set_dynamics(self, **kw) -> None:
        """Keyword names as ``pybullet.changeDynamics`` (mass, lateralFriction, spinningFriction, ...)."""
        self.world.p.changeDynamics(self.uid, -1, **kw)


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera looking at ``target`` from ``distance`` metres, tilted ``tilt`` rad away from
    straight down towards azimuth ``azimuth`` (rad about +Z). Serialisable; re-renders exactly."""

    distance: float = 1.0  # paper: nominal 1.0 m
    tilt: float = math.radians(20.0)  # paper: nominal 20 deg from the downward direction
    azimuth: float = 0.0
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    width: int = 320  # 320x240 keeps a 30 cm workspace at ~1.5 mm/px from 1 m: ample for 1 cm grasps
    height: int = 240
    fov_deg: float = 45.0  # vertical field of view, about a RealSense D435's
    near: float = 0.1
    far: float = 2.0

    def __post_init__(self):
        if not (self.near > 0 and self.far > self.near):
            raise ValueError(f"near/far: need 0 < near < far, got {self.near}, {self.far}")
        if not (self.near < self.distance < self.far):
            raise ValueError(f"distance: must lie in (near, far) = ({self.near}, {self.far}), got {self.distance}")
        if not (0.0 <= self.tilt < math.pi / 2):
            raise ValueError(f"tilt: expected [0, pi/2) rad, got {self.tilt}")
        if self.width < 8 or self.height < 8:
            raise ValueError(f"width/height: expected >= 8 px, got {self.width}x{self.height}")

    @classmethod
    def sample(cls, rng: np.random.Generator, target=(0.0, 0.0, 0.0), **kw) -> "CameraSpec":
        """Paper: distance 1.0 m +- 0.25 m, tilt 20 deg +- 15 deg (both uniform), azimuth uniform."""
        return cls(distance=float(rng.uniform(0.75, 1.25)), tilt=float(math.radians(rng.uniform(5.0, 35.0))),
                   azimuth=float(rng.uniform(0.0, 2 * math.pi)), target=tuple(float(v) for v in target), **kw)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "CameraSpec":
        d = dict(d)
        d["target"] = tuple(d["target"])
        return cls(**d)

    @property
    def eye(self) -> np.ndarray:
        t = np.asarray(self.target, dtype=np.float64)
        d = np.array([math.sin(self.tilt) * math.cos(self.azimuth), math.sin(self.tilt) * math.sin(self.azimuth),
                      math.cos(self.tilt)])
        return t + self.distance * d

    @property
    def intrinsic(self) -> np.ndarray:
        """(3,3) K in pixels (principal point at the image centre)."""
        f = 0.5 * self.height / math.tan(math.radians(self.fov_deg) / 2)
        return np.array([[f, 0, self.width / 2], [0, f, self.height / 2], [0, 0, 1.0]])


@dataclass
class CameraData:
    """One rendered view. ``points`` (N,3) float32 world frame, ``labels`` (N,) int32 pybullet body
    uid per point (-1 never appears: background pixels are dropped), ``depth`` (H,W) metres
    (``far`` where nothing was hit), ``segmentation`` (H,W) body uid or -1."""

    points: np.ndarray
    labels: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray

    def to_open3d(self):
        """The cloud as an ``open3d.geometry.PointCloud`` (labels are not carried: keep ``labels``)."""
        import open3d as o3d

        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(self.points.astype(np.float64))
        return pc


class Camera:
    """Renders depth + segmentation with the software TinyRenderer (works headless, deterministic)."""

    def __init__(self, world: World, spec: CameraSpec):
        self.world, self.spec = world, spec
        s = spec
        up = np.array([math.cos(s.azimuth + math.pi), math.sin(s.azimuth + math.pi), 0.0]) if s.tilt > 1e-6 \
            else np.array([0.0, 1.0, 0.0])
        # pybullet wants the "up" of the image; any vector not parallel to the view axis works.
        fwd = np.asarray(s.target) - s.eye
        fwd /= np.linalg.norm(fwd)
        up = up - fwd * (up @ fwd)
        if np.linalg.norm(up) < 1e-6:
            up = np.array([0.0, 1.0, 0.0]) - fwd * fwd[1]
        self._up = up / np.linalg.norm(up)
        self.view = world.p.computeViewMatrix(s.eye.tolist(), list(s.target), self._up.tolist())
        self.proj = world.p.computeProjectionMatrixFOV(s.fov_deg, s.width / s.height, s.near, s.far)

    def render(self, exclude_uids: tuple[int, ...] = ()) -> CameraData:
        """Depth image -> world-frame cloud. ``exclude_uids``: bodies whose pixels are dropped (the
        table plane, typically)."""
        s = self.spec
        _, _, _, zbuf, seg = self.world.p.getCameraImage(
            s.width, s.height, self.view, self.proj, renderer=pybullet.ER_TINY_RENDERER,
            flags=pybullet.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX)
        zbuf = np.asarray(zbuf, dtype=np.float64).reshape(s.height, s.width)
        seg = np.asarray(seg, dtype=np.int64).reshape(s.height, s.width)
        uid = np.where(seg >= 0, seg & ((1 << 24) - 1), -1).astype(np.int32)
        # OpenGL's non-linear z-buffer -> metric depth along the optical axis.
        depth = s.far * s.near / (s.far - (s.far - s.near) * zbuf)
        valid = (uid >= 0) & (zbuf < 1.0)
        for u in exclude_uids:
            valid &= uid != u
        v_idx, u_idx = np.nonzero(valid)
        K = s.intrinsic
        z = depth[v_idx, u_idx]
        # Pixel rows grow downwards while the camera's y (image up) grows upwards.
        x_c = (u_idx + 0.5 - K[0, 2]) / K[0, 0] * z
        y_c = -(v_idx + 0.5 - K[1, 2]) / K[1, 1] * z
        pts_cam = np.stack([x_c, y_c, -z], axis=1)  # OpenGL camera: looks down -z
        R_world_cam = self.R_world_cam
        pts = pts_cam @ R_world_cam.T + s.eye
        return CameraData(points=pts.astype(np.float32), labels=uid[v_idx, u_idx].astype(np.int32),
                          depth=depth.astype(np.float32), segmentation=uid)

    @property
    def R_world_cam(self) -> np.ndarray:
        """Columns: camera x (image right), y (image up), z (backwards, OpenGL) in world."""
        fwd = np.asarray(self.spec.target, dtype=np.float64) - self.spec.eye
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, self._up)
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        return np.stack([right, up, -fwd], axis=1)
