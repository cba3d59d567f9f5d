"""The physics world: one ``BulletClient`` per ``World`` and thin wrappers around what lives in it.

Every pybullet call in ``sim/`` goes through ``World.p`` (a ``pybullet_utils.bullet_client``), so
several worlds can live in one process (the data generator runs one per worker) and no global
pybullet state leaks between tests.

Frames: the world frame has +Z up, the table top is the plane z = 0. Poses are ``model.pose.Pose``
(gripper/body frame -> world); pybullet quaternions are (x, y, z, w) like ours. Cameras follow
``planners.camera`` (OpenCV pinhole, pixel (u, v) at image coordinates (u, v)), the convention the
service reads depth frames in.
"""
from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, replace

import numpy as np
import pybullet
import pybullet_data
from pybullet_utils import bullet_client

from model.pose import Pose, quat_to_matrix, rotation_to_quat
from planners.camera import backproject, check_box, in_box

__all__ = ["World", "Body", "Camera", "CameraSpec", "CameraData", "DepthNoise", "WORKSPACE", "DATA_PATH",
           "TIME_STEP", "intrinsics_from_projection"]

DATA_PATH = pybullet_data.getDataPath()
#: 240 Hz is Bullet's default and the step its contact parameters are tuned for.
TIME_STEP = 1.0 / 240.0


def pose_to_pq(pose: Pose) -> tuple[list[float], list[float]]:
    return [float(v) for v in pose.t], rotation_to_quat(pose.R)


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
        step = self.p.stepSimulation  # one lookup: BulletClient builds a partial per attribute access
        for _ in range(n):
            step()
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
        self.set_pq(*pose_to_pq(pose))

    def set_pq(self, pos: list[float], quat: list[float]) -> None:
        """``set_pose`` from a position and an xyzw quaternion (``pose_to_pq``), velocities zeroed."""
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

    def visual_distance(self, points) -> np.ndarray:
        """(N,) m from each world point (N, 3) to the nearest surface of the base link's visual
        meshes, i.e. what the camera renders; collisions use the collision geometry, which a URDF
        may give separately (the household meshes do). inf where the body has no visual mesh."""
        p = self.world.p
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        # the base pose is its inertial frame; visual frames are given in the link frame
        info = p.getDynamicsInfo(self.uid, -1)
        base = self.pose @ pq_to_pose(info[3], info[4]).inverse()
        out = np.full(len(pts), np.inf)
        for v in p.getVisualShapeData(self.uid):
            if v[1] != -1 or v[2] != p.GEOM_MESH or not v[4]:
                continue
            T = base @ pq_to_pose(v[5], v[6])
            q = (pts - T.t) @ T.R  # into the mesh's frame
            out = np.minimum(out, _mesh_distances(v[4].decode(), tuple(float(x) for x in v[3]), q))
        return out

    def dynamics(self) -> dict:
        info = self.world.p.getDynamicsInfo(self.uid, -1)
        return {"mass": info[0], "lateral_friction": info[1], "spinning_friction": info[7]}

    def set_dynamics(self, **kw) -> None:
        """Keyword names as ``pybullet.changeDynamics`` (mass, lateralFriction, spinningFriction, ...)."""
        self.world.p.changeDynamics(self.uid, -1, **kw)


@functools.lru_cache(maxsize=32)
def _raycasting_scene(path: str, scale: tuple[float, float, float]):
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(path)
    t = o3d.t.geometry.TriangleMesh()
    t.vertex.positions = o3d.core.Tensor((np.asarray(m.vertices) * np.asarray(scale)).astype(np.float32))
    t.triangle.indices = o3d.core.Tensor(np.asarray(m.triangles).astype(np.int32))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(t)
    return scene


def _mesh_distances(path: str, scale: tuple[float, float, float], q: np.ndarray) -> np.ndarray:
    import open3d as o3d

    d = _raycasting_scene(path, scale).compute_distance(o3d.core.Tensor(q.astype(np.float32)))
    return d.numpy().astype(np.float64)


#: The work area every cloud is clipped to, (x_lo, y_lo, z_lo, x_hi, y_hi, z_hi) m in the world
#: frame. The table is an infinite plane: unclipped, a 640x480 frame holds ~300k table points. x, y:
#: ``sim.scene.KEEP_HALF`` (objects whose centre leaves |x|, |y| <= 0.22 m are taken out of a scene
#: and of the cell), so everything a scene still counts is in view; z from 2 cm below the table
#: (room for depth noise) to 0.5 m, above any settled pile and below the lowest camera (0.61 m).
WORKSPACE = (-0.22, -0.22, -0.02, 0.22, 0.22, 0.5)


@dataclass(frozen=True)
class DepthNoise:
    """A stereo depth camera's errors, seeded (``Camera.render``'s ``noise_key`` picks the draw).

    * axial Gaussian noise of sigma ``sigma_at_1m * z**2`` (m; z in m): a stereo camera's depth
      error grows with z^2 / (focal length x baseline). 1.5 mm at 1 m is Intel's RMS formula
      z^2 x subpixel / (f x baseline) for a D415 (55 mm baseline, 0.08 px subpixel, f ~ 970 px at
      1280x720): its depth at full resolution, the RealSense-class figure a cell would use;
    * dropout at depth edges: a pixel whose depth differs from one of its 4 neighbours by more
      than ``edge_jump`` m (or that borders a pixel with no return) reports no depth (0) with
      probability ``edge_dropout`` -- stereo matching fails on occlusion boundaries.
    """

    sigma_at_1m: float = 0.0015
    edge_jump: float = 0.01
    edge_dropout: float = 0.5
    seed: int = 0

    def __post_init__(self):
        for name, hi in (("sigma_at_1m", 0.05), ("edge_jump", 1.0), ("edge_dropout", 1.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or not (math.isfinite(v) and 0 <= v <= hi):
                raise ValueError(f"{name}: expected a number in [0, {hi}], got {v!r}")
        if self.edge_jump <= 0:
            raise ValueError(f"edge_jump: expected metres > 0, got {self.edge_jump!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed: expected an integer >= 0, got {self.seed!r}")

    def apply(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(H, W) metres (0 = no return) -> noisy copy; pixels without a return stay 0."""
        hit = depth > 0
        out = depth.astype(np.float64, copy=True)
        # Edges from the clean depth: the occlusion boundary is a property of the scene, not of
        # the noise, and noise must not turn a flat table into edges.
        # Replicated border: the frame's edge is not an occlusion boundary.
        pad = np.pad(np.where(hit, depth, np.inf), 1, mode="edge")
        c = pad[1:-1, 1:-1]
        with np.errstate(invalid="ignore"):
            jump = np.zeros(depth.shape, bool)
            for nb in (pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]):
                jump |= ~(np.abs(nb - c) <= self.edge_jump)
        noise = rng.standard_normal(depth.shape)
        drop = rng.random(depth.shape) < self.edge_dropout
        out = out + noise * self.sigma_at_1m * out ** 2
        out[~hit | (jump & drop)] = 0.0
        return out

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera looking at ``target`` from ``distance`` metres, tilted ``tilt`` rad away from
    straight down towards azimuth ``azimuth`` (rad about +Z), whose clouds are clipped to the world
    box ``workspace``; ``noise`` None renders exact depth. Serialisable; re-renders exactly.

    The pose (distance, tilt, azimuth, target) is drawn per scene; the rest is the sensor
    (``with_sensor`` swaps it, e.g. to re-render stored scenes with another camera)."""

    distance: float = 1.0  # paper: nominal 1.0 m
    tilt: float = math.radians(20.0)  # paper: nominal 20 deg from the downward direction
    azimuth: float = 0.0
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # RealSense-class: 640x480 at a 42 deg vertical field of view is 1.60 mm per pixel at 1 m
    # (2 tan 21 deg / 480), a D415's vertical FOV (40-42 deg); a 30 cm workspace spans ~190 px.
    width: int = 640
    height: int = 480
    fov_deg: float = 42.0  # vertical
    near: float = 0.1
    far: float = 2.0
    workspace: tuple[float, float, float, float, float, float] | None = WORKSPACE
    noise: DepthNoise | None = None

    def __post_init__(self):
        if not (self.near > 0 and self.far > self.near):
            raise ValueError(f"near/far: need 0 < near < far, got {self.near}, {self.far}")
        if not (self.near < self.distance < self.far):
            raise ValueError(f"distance: must lie in (near, far) = ({self.near}, {self.far}), got {self.distance}")
        if not (0.0 <= self.tilt < math.pi / 2):
            raise ValueError(f"tilt: expected [0, pi/2) rad, got {self.tilt}")
        if self.width < 8 or self.height < 8:
            raise ValueError(f"width/height: expected >= 8 px, got {self.width}x{self.height}")
        if not (0.0 < self.fov_deg < 180.0):
            raise ValueError(f"fov_deg: expected (0, 180) degrees, got {self.fov_deg}")
        if self.workspace is not None:
            object.__setattr__(self, "workspace", tuple(float(v) for v in check_box(self.workspace, "workspace")))
        if self.noise is not None and not isinstance(self.noise, DepthNoise):
            raise ValueError(f"noise: expected a DepthNoise or None, got {type(self.noise).__name__}")

    @classmethod
    def sample(cls, rng: np.random.Generator, target=(0.0, 0.0, 0.0), **kw) -> "CameraSpec":
        """Paper: distance 1.0 m +- 0.25 m, tilt 20 deg +- 15 deg (both uniform), azimuth uniform."""
        return cls(distance=float(rng.uniform(0.75, 1.25)), tilt=float(math.radians(rng.uniform(5.0, 35.0))),
                   azimuth=float(rng.uniform(0.0, 2 * math.pi)), target=tuple(float(v) for v in target), **kw)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["workspace"] = None if self.workspace is None else list(self.workspace)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "CameraSpec":
        """Inverse of ``to_dict``. Specs written before the workspace and noise fields (data v1,
        320x240) lack them: they get the default box and no noise, and keep their own resolution."""
        d = dict(d)
        d["target"] = tuple(d["target"])
        if d.get("workspace") is not None:
            d["workspace"] = tuple(d["workspace"])
        elif "workspace" not in d:
            d["workspace"] = WORKSPACE
        if d.get("noise") is not None:
            d["noise"] = DepthNoise(**d["noise"])
        return cls(**d)

    def sensor_dict(self) -> dict:
        """Everything but the pose: what must match for two scenes to be seen by the same camera."""
        d = self.to_dict()
        for k in ("distance", "tilt", "azimuth", "target"):
            d.pop(k)
        return d

    def with_sensor(self, sensor: "CameraSpec") -> "CameraSpec":
        """This pose with ``sensor``'s resolution, field of view, range, workspace and noise."""
        if not isinstance(sensor, CameraSpec):
            raise ValueError(f"sensor: expected a CameraSpec, got {type(sensor).__name__}")
        return replace(sensor, distance=self.distance, tilt=self.tilt, azimuth=self.azimuth, target=self.target)

    @property
    def eye(self) -> np.ndarray:
        t = np.asarray(self.target, dtype=np.float64)
        d = np.array([math.sin(self.tilt) * math.cos(self.azimuth), math.sin(self.tilt) * math.sin(self.azimuth),
                      math.cos(self.tilt)])
        return t + self.distance * d

    @property
    def mm_per_pixel_at_1m(self) -> float:
        return 1000.0 * 2.0 * math.tan(math.radians(self.fov_deg) / 2) / self.height


@dataclass
class CameraData:
    """One rendered view, in the OpenCV convention of ``planners.camera``.

    ``points`` (N, 3) float32 world frame: the valid pixels inside the spec's workspace box, in
    row-major pixel order; ``labels`` (N,) int32 pybullet body uid per point (the table is a body
    like any other; ``Scene.render`` maps uids to instances, -1 for the table); ``pixels`` (N, 2)
    int32 (u, v) = (column, row) of each point; ``depth`` (H, W) float32 metres along the optical
    axis, 0 where there is no return (nothing hit within ``far``, or dropped by the noise model),
    noisy when the spec has noise; ``segmentation`` (H, W) body uid or -1; ``K`` (3, 3) and
    ``T_world_camera`` (4, 4) float64. ``planners.camera.backproject(depth, K, T_world_camera)``
    clipped to the workspace is ``points`` exactly."""

    points: np.ndarray
    labels: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray
    K: np.ndarray
    T_world_camera: np.ndarray
    pixels: np.ndarray

    def to_open3d(self):
        """The cloud as an ``open3d.geometry.PointCloud`` (labels are not carried: keep ``labels``)."""
        import open3d as o3d

        pc = o3d.geometry.PointCloud()
        pc.points = o3d.utility.Vector3dVector(self.points.astype(np.float64))
        return pc


def intrinsics_from_projection(proj, width: int, height: int) -> np.ndarray:
    """OpenCV K of a pybullet (OpenGL, column-major) projection matrix as TinyRenderer samples it.

    TinyRenderer rasterises at integer window coordinates (pixel corners, not centres) and pybullet
    returns the rows top first, so pixel (u, v) is window point (u, H - 1 - v): cx = W/2, cy = H/2 - 1
    for a centred frustum. Measured: with this K the table plane's pixels back-project to
    |z| < 2e-6 m at 100x80 .. 640x480 and any camera roll; the pixel-centre convention (u + 0.5)
    puts them 0.5-1 mm off at 640x480, 1 m.
    """
    P = np.asarray(proj, dtype=np.float64).reshape(4, 4, order="F")
    return np.array([[0.5 * width * P[0, 0], 0.0, 0.5 * width * (1.0 - P[0, 2])],
                     [0.0, 0.5 * height * P[1, 1], 0.5 * height * (1.0 + P[1, 2]) - 1.0],
                     [0.0, 0.0, 1.0]])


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
        #: (3, 3) OpenCV intrinsics of the frame TinyRenderer draws.
        self.K = intrinsics_from_projection(self.proj, s.width, s.height)
        # The view matrix maps world -> OpenGL camera (x right, y up, z backwards); OpenCV's camera
        # flips y and z. Taken from pybullet's own matrix so that it is the pose the image was drawn with.
        V = np.asarray(self.view, dtype=np.float64).reshape(4, 4, order="F")
        #: (4, 4) camera (OpenCV) -> world.
        self.T_world_camera = np.linalg.inv(V) @ np.diag([1.0, -1.0, -1.0, 1.0])
        self.T_world_camera[3] = (0.0, 0.0, 0.0, 1.0)

    def render(self, noise_key: tuple[int, ...] = ()) -> CameraData:
        """Depth image -> world-frame cloud clipped to the workspace, every body seen included.
        ``noise_key``: integers (>= 0) that select the noise draw together with the noise seed
        (``Scene.render`` passes the scene seed and the frame number)."""
        s = self.spec
        _, _, _, zbuf, seg = self.world.p.getCameraImage(
            s.width, s.height, self.view, self.proj, renderer=pybullet.ER_TINY_RENDERER,
            flags=pybullet.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX)
        zbuf = np.asarray(zbuf, dtype=np.float64).reshape(s.height, s.width)
        seg = np.asarray(seg, dtype=np.int64).reshape(s.height, s.width)
        uid = np.where(seg >= 0, seg & ((1 << 24) - 1), -1).astype(np.int32)
        # OpenGL's non-linear z-buffer -> metric depth along the optical axis; 0 = no return.
        hit = (uid >= 0) & (zbuf < 1.0)
        depth = np.where(hit, s.far * s.near / (s.far - (s.far - s.near) * zbuf), 0.0)
        if s.noise is not None:
            depth = s.noise.apply(depth, np.random.default_rng([s.noise.seed, *(int(k) for k in noise_key)]))
        # float32 first: the stored depth image must back-project to exactly this cloud.
        depth = depth.astype(np.float32)
        pts, valid = backproject(depth, self.K, self.T_world_camera, max_range=s.far)
        v_idx, u_idx = np.nonzero(valid)
        if s.workspace is not None:
            keep = in_box(pts, s.workspace)
            pts, v_idx, u_idx = pts[keep], v_idx[keep], u_idx[keep]
        return CameraData(points=pts.astype(np.float32), labels=uid[v_idx, u_idx].astype(np.int32), depth=depth,
                          segmentation=uid, K=self.K.copy(), T_world_camera=self.T_world_camera.copy(),
                          pixels=np.stack([u_idx, v_idx], axis=1).astype(np.int32))
