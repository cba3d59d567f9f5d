"""Scene specs: small, seeded, JSON-serialisable descriptions that re-create a world exactly.

A ``SceneSpec`` stores the *settled* object poses and the camera, so rebuilding needs no physics:
the replay harness and the trainer load the objects at those poses and render (bit for bit the
same cloud: table included, clipped to the camera's workspace box, noise seeded by the spec).
``generate_scene`` does the dropping and settling once, with ``seed`` as its only randomness.
"""
from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from model.pose import Pose
from sim.objects import ObjectSet, load_object_set
from sim.world import Body, Camera, CameraData, CameraSpec, World, pq_to_pose

log = logging.getLogger(__name__)

__all__ = ["ObjectSpec", "SceneSpec", "Scene", "generate_scene", "build_scene", "scene_drift", "body_drift",
           "SETTLES", "WORKSPACE_HALF"]

#: How ``generate_scene`` ends the drop. "v1" (every scene and dataset so far): every body below
#: 20 mm/s, or 1.5 s. "rest": then also damped and checked until the stored poses stay put (each
#: object moves <= ``REST_TOL`` in ``REST_CHECK_S`` from rest, the cell's approach): v1 leaves a
#: third of the household isolated scenes rolling (clients/replay/RESULTS.md U).
SETTLES = ("v1", "rest")
REST_TOL = 5e-4  # m
REST_CHECK_S = 0.25  # s
_BULLET_DAMPING = 0.04  # pybullet's default linear and angular damping

#: objects are dropped over the square |x|, |y| <= 0.15 m (VGN's 0.3 m workspace) ...
WORKSPACE_HALF = 0.15
#: ... and removed after settling when they rolled beyond this (the camera's workspace box,
#: ``sim.world.WORKSPACE``, spans the same square).
KEEP_HALF = 0.22


@dataclass(frozen=True)
class ObjectSpec:
    """One object instance: ``position`` (3,) m and ``quaternion`` (x,y,z,w) of its base (centre of
    mass) frame in the world, after settling."""

    object_id: str
    scale: float
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]

    @property
    def pose(self) -> Pose:
        return pq_to_pose(self.position, self.quaternion)


@dataclass(frozen=True)
class SceneSpec:
    seed: int
    object_set: str
    objects: tuple[ObjectSpec, ...]
    camera: CameraSpec = field(default_factory=CameraSpec)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["camera"] = self.camera.to_dict()
        return d

    def to_json(self) -> str:
        # repr-exact floats: json writes the shortest round-tripping decimal, so re-loading is exact.
        return json.dumps(self.to_dict(), separators=(",", ":"))

    @classmethod
    def from_dict(cls, d: dict) -> "SceneSpec":
        objs = tuple(ObjectSpec(o["object_id"], float(o["scale"]), tuple(o["position"]), tuple(o["quaternion"]))
                     for o in d["objects"])
        return cls(int(d["seed"]), str(d["object_set"]), objs, CameraSpec.from_dict(d["camera"]))

    @classmethod
    def from_json(cls, s: str) -> "SceneSpec":
        return cls.from_dict(json.loads(s))

    def with_sensor(self, sensor: CameraSpec) -> "SceneSpec":
        """The same scene and camera pose seen by ``sensor`` (labels do not depend on the camera,
        so a stored dataset can be re-rendered with another one instead of relabelled)."""
        return replace(self, camera=self.camera.with_sensor(sensor))


@dataclass
class Scene:
    """A built world: ``bodies[i]`` is the instance of ``spec.objects[i]``; ``table`` the plane.
    ``frames``: views rendered so far (the next one's noise draw, when the camera has noise)."""

    world: World
    spec: SceneSpec
    table: Body
    bodies: list[Body]
    frames: int = 0

    def instance_of(self, uid: int) -> int:
        """Pybullet body uid -> object index in the spec (-1 for the table or anything else)."""
        for i, b in enumerate(self.bodies):
            if b.uid == uid:
                return i
        return -1

    def render(self, camera: CameraSpec | None = None) -> CameraData:
        """What the camera sees inside its workspace box, table included, with ``labels`` = object
        index in the spec (-1: the table, or any other body). With depth noise each call is a new
        frame: the draw is keyed by (scene seed, frame number), so rebuilding the spec and rendering
        the same number of times reproduces every frame."""
        key = (self.spec.seed % 2 ** 64, self.frames)  # the noise rng takes integers >= 0
        data = Camera(self.world, camera or self.spec.camera).render(noise_key=key)
        self.frames += 1
        lut = np.full(max([b.uid for b in self.bodies] + [int(data.labels.max(initial=0))]) + 1, -1, np.int32)
        for i, b in enumerate(self.bodies):
            lut[b.uid] = i
        data.labels = lut[data.labels]
        return data


def build_scene(spec: SceneSpec, world: World | None = None, object_set: ObjectSet | None = None) -> Scene:
    """Load the table and every object of ``spec`` at its settled pose (no physics step)."""
    world = world or World()
    world.reset()
    oset = object_set or load_object_set(spec.object_set)
    table = world.add_table()
    bodies = []
    for o in spec.objects:
        info = oset.info(o.object_id)
        b = world.load_urdf(info.urdf, scale=o.scale)
        b.set_pose(o.pose)
        # Uniform density 1000 kg/m^3 (the perturbation mean, labels.py): URDF masses are placeholders.
        b.set_dynamics(mass=1000.0 * info.volume * o.scale ** 3, lateralFriction=0.5, spinningFriction=0.005)
        bodies.append(b)
    return Scene(world, spec, table, bodies)


def scene_drift(spec: SceneSpec, seconds: float = 0.25, object_set: ObjectSet | None = None) -> np.ndarray:
    """(n_objects,) m each object of ``spec`` moves in ``seconds`` of physics from its stored pose,
    nothing touching it: how far a scene is from the rest the planner assumes. The default is the
    time of the cell's 5 cm approach at 0.2 m/s."""
    if not (0.0 < seconds <= 10.0):
        raise ValueError(f"seconds: expected (0, 10], got {seconds}")
    scene = build_scene(spec, object_set=object_set)
    try:
        return body_drift(scene.world, scene.bodies, seconds)
    finally:
        scene.world.close()


def body_drift(world: World, bodies: list[Body], seconds: float) -> np.ndarray:
    """(len(bodies),) m each body moves while ``world`` steps ``seconds`` from its current state."""
    p0 = np.array([b.pos_quat()[0] for b in bodies]).reshape(-1, 3)
    world.step(int(round(seconds / world.time_step)))
    p1 = np.array([b.pos_quat()[0] for b in bodies]).reshape(-1, 3)
    return np.linalg.norm(p1 - p0, axis=1)


def _bring_to_rest(world: World, bodies: list[Body], rounds: int = 8) -> bool:
    """Damp the rocking and rolling Bullet lets go on (it has no rolling friction) until, released
    from rest at its pose with the default damping, every body stays within ``REST_TOL`` for
    ``REST_CHECK_S``: the scene a camera may see before a hand moves. False if ``rounds`` did not do it."""
    for _ in range(rounds):
        for b in bodies:
            b.set_dynamics(linearDamping=0.9, angularDamping=0.9)
        _settle(world, bodies, max_time=2.0, tol=1e-3)
        for b in bodies:
            b.set_dynamics(linearDamping=_BULLET_DAMPING, angularDamping=_BULLET_DAMPING)
        for b in bodies:
            b.set_pq(*b.pos_quat())  # at rest, as build_scene loads it
        state = world.save_state()
        if float(body_drift(world, bodies, REST_CHECK_S).max(initial=0.0)) <= REST_TOL:
            world.restore_state(state)
            world.p.removeState(state)
            return True
        world.p.removeState(state)  # not at rest: go on from where it moved to
    return False


def _settle(world: World, bodies: list[Body], max_time: float = 1.5, tol: float = 0.02) -> None:
    """Step until every body is (nearly) at rest, at most ``max_time`` simulated seconds."""
    for _ in range(int(max_time / world.time_step / 10)):
        world.step(10)
        if all(np.linalg.norm(b.velocity()[0]) < tol and np.linalg.norm(b.velocity()[1]) < 5 * tol for b in bodies):
            return


def generate_scene(seed: int, object_ids: list[str], n_objects: int | tuple[int, int] = (1, 12),
                   object_set: str = "pybullet", world: World | None = None,
                   sensor: CameraSpec | None = None, settle: str = "v1") -> SceneSpec:
    """Drop ``n_objects`` (an int, or a uniform (lo, hi) range: the paper's 1-12) objects drawn
    from ``object_ids`` into the workspace, let them settle, and return the spec. Objects that
    rolled out of the workspace are left out of the spec. Deterministic in ``seed``. The camera
    pose is drawn (paper); ``sensor``'s resolution, range, workspace and noise are used (None:
    ``CameraSpec()``'s), and do not change any other draw. ``settle``: one of ``SETTLES`` ("rest"
    uses the same draws as "v1" and settles further)."""
    if not object_ids:
        raise ValueError("object_ids: empty")
    if settle not in SETTLES:
        raise ValueError(f"settle: expected one of {SETTLES}, got {settle!r}")
    rng = np.random.default_rng(seed)
    lo, hi = (n_objects, n_objects) if isinstance(n_objects, int) else n_objects
    if not (1 <= lo <= hi):
        raise ValueError(f"n_objects: expected 1 <= lo <= hi, got {n_objects}")
    n = int(rng.integers(lo, hi + 1))
    oset = load_object_set(object_set)
    own = world is None
    world = world or World()
    try:
        world.reset()
        world.add_table()
        bodies, specs = [], []
        for _ in range(n):
            oid = object_ids[int(rng.integers(len(object_ids)))]
            info = oset.info(oid)
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
            radius = 0.5 * float(np.linalg.norm(info.extents)) * info.scale
            pos = np.array([rng.uniform(-WORKSPACE_HALF, WORKSPACE_HALF) * 0.8,
                            rng.uniform(-WORKSPACE_HALF, WORKSPACE_HALF) * 0.8, 0.05 + radius])
            b = world.load_urdf(info.urdf, scale=info.scale)
            b.set_pose(pq_to_pose(pos, q))
            b.set_dynamics(mass=1000.0 * info.volume * info.scale ** 3, lateralFriction=0.5, spinningFriction=0.005)
            # Drop one at a time: a pile grows without objects spawning inside each other.
            _settle(world, [b, *bodies], max_time=1.0)
            bodies.append(b)
            specs.append((oid, info.scale, b))
        _settle(world, bodies, max_time=1.5)
        if settle == "rest" and not _bring_to_rest(world, bodies):
            log.warning("scene %d: not at rest after settling; stored as it is", seed)
        objs = []
        for oid, scale, b in specs:
            pos, quat = b.pos_quat()
            if abs(pos[0]) > KEEP_HALF or abs(pos[1]) > KEEP_HALF or pos[2] < -0.05:
                continue
            objs.append(ObjectSpec(oid, float(scale), tuple(float(v) for v in pos), tuple(float(v) for v in quat)))
        camera = CameraSpec.sample(rng)
        if sensor is not None:
            camera = camera.with_sensor(sensor)
        return SceneSpec(int(seed), object_set, tuple(objs), camera)
    finally:
        if own:
            world.close()
