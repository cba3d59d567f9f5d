"""Grasp execution and robustness labels.

Two ways to execute a grasp, sharing the close-and-lift part:

* ``execute_grasp`` (replay harness, issue 7): the open hand appears at the pre-grasp pose
  ``T_world_pregrasp = T_world_grasp * T_grasp_pregrasp`` (``PREGRASP_BACKOFF`` behind, along -z),
  moves in a straight line to the grasp (a contact on the way aborts: ``COLLISION``; what counts
  as one is the cell's ``approach_stop``, ``APPROACH_STOPS``), closes, lifts ``LIFT`` m and reports
  which object, if any, came up ``LIFT_SUCCESS`` m.
* ``run_trial`` (labels): the open hand is placed directly at the grasp (a placement in collision
  is a failed trial), then closes and lifts. Skipping the approach is the labelling protocol's
  choice (paper: success = lifted >= 0.15 m); the collision label covers the hand in the way.

``label_grasp`` implements the paper's robustness: collision label 1 and robustness 0 without any
trial when the open hand at the nominal grasp intersects the scene; otherwise the success rate
over ``n_trials`` trials under independent Gaussian perturbations of the grasp translation
(sigma 2.5 mm per axis), orientation (1 deg per axis, axis-angle in the gripper frame), object
density (sigma 200 kg/m^3 about 1000, clipped to [500, 2000]) and lateral friction (sigma 0.1 about
0.5, clipped to [0.1, 1.0]) with spinning friction = 0.01 m x lateral friction (a ~1 cm contact patch).
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from model.pose import Pose
from planners.hand import PRE_GRASP_DISTANCE
from sim.gripper import Gripper
from sim.scene import Scene

__all__ = ["Outcome", "TrialResult", "Perturbation", "Label", "LabelProtocol", "PROTOCOLS", "run_trial", "execute_grasp",
           "approach_blocked", "close_and_lift", "APPROACH_STOPS",
           "label_grasp", "frozen_bodies", "PREGRASP_BACKOFF", "LIFT", "LIFT_SUCCESS", "PERTURBATION"]

PREGRASP_BACKOFF = PRE_GRASP_DISTANCE  # m behind the grasp along -z: clears the finger depth
LIFT = 0.17  # m the hand rises; a little above LIFT_SUCCESS so an object may settle in the fingers
LIFT_SUCCESS = 0.15  # m an object must rise (paper)
LIFT_SPEED = 0.5  # m/s
NOMINAL_DENSITY = 1000.0  # kg/m^3, the perturbation mean (the paper gives only sigma and clip range)
NOMINAL_FRICTION = 0.5
SPIN_PER_LATERAL = 0.01  # m; Bullet's spinning friction is a torque per newton, i.e. a length
#: objects whose AABB is farther than this from the TCP are static during trials: the hand spans
#: 0.21 m, so nothing beyond ~0.11 m of the TCP can be touched while closing and lifting.
FREEZE_DISTANCE = 0.12
#: What stops the cell's approach, as ``Gripper.move_linear``'s ``min_force``. "contact" (the
#: protocol, VGN's rule): any contact point Bullet reports, speculative points included, which
#: stop the hand with the surfaces still 0.3-3 mm apart and no force between them (clients/replay/
#: RESULTS.md T). "force": a contact that carries normal force, i.e. the hand pushes on something.
APPROACH_STOPS: dict[str, float | None] = {"contact": None, "force": 0.0}


class Outcome(IntEnum):
    SUCCESS = 0
    COLLISION = 1  # the hand intersects the scene at the grasp (or touched something on approach)
    EMPTY = 2  # the fingers closed on nothing
    SLIPPED = 3  # closed on something, but it did not come up LIFT_SUCCESS m


@dataclass(frozen=True)
class TrialResult:
    outcome: Outcome
    width: float  # finger opening after closing, m
    lifted: tuple[int, ...]  # object indices (scene spec) that rose >= LIFT_SUCCESS m
    rise: float  # how far the target (or, without a target, the highest-rising object) rose, m


@dataclass(frozen=True)
class Perturbation:
    """Paper protocol values (experiment.tex)."""

    sigma_t: float = 0.0025  # m per axis
    sigma_r: float = float(np.radians(1.0))  # rad per axis
    sigma_density: float = 200.0
    density_clip: tuple[float, float] = (500.0, 2000.0)
    sigma_friction: float = 0.1
    friction_clip: tuple[float, float] = (0.1, 1.0)


PERTURBATION = Perturbation()


@dataclass(frozen=True)
class LabelProtocol:
    """How the trials of one label are run; ``PROTOCOLS`` names the two a dataset may use.

    ``full`` is the paper's protocol as data v1 and the start of data v2 ran it. ``fast`` is the
    measured cheaper one (issue 12 item 4; agreement with ``full`` in data/README.md, from
    ``equigq data shortcut-agreement``): bodies farther than 5 cm from the TCP are static instead of
    12 cm, and after the early-stop checkpoint two more checkpoints end clear-cut grasps. The
    perturbations, the motions, the trial count and the success test are the same (a faster lift
    was measured and rejected). ``checkpoints``: ``(n, lo, hi)``: stop after ``n`` trials when the successes are
    ``<= lo`` or ``>= hi``; checked after ``label_grasp``'s ``early_stop``."""

    name: str
    lift_speed: float = LIFT_SPEED  # m/s
    freeze_distance: float = FREEZE_DISTANCE  # m, AABB gap to the TCP beyond which a body is static in trials
    checkpoints: tuple[tuple[int, int, int], ...] = ()

    def __post_init__(self):
        if not (np.isfinite(self.lift_speed) and self.lift_speed > 0):
            raise ValueError(f"lift_speed: expected m/s > 0, got {self.lift_speed!r}")
        if not self.freeze_distance > 0:
            raise ValueError(f"freeze_distance: expected metres > 0 (inf: nothing frozen), got {self.freeze_distance!r}")
        for c in self.checkpoints:
            if len(c) != 3 or not (c[0] >= 1 and 0 <= c[1] < c[2] <= c[0]):
                raise ValueError(f"checkpoints: expected (n, lo, hi) with 0 <= lo < hi <= n, got {c!r}")


#: the protocols a dataset folder may be labelled with (``GenerationConfig.label``).
PROTOCOLS = {
    "full": LabelProtocol("full"),
    "fast": LabelProtocol("fast", freeze_distance=0.05, checkpoints=((10, 2, 8), (15, 3, 12))),
}


@dataclass(frozen=True)
class Label:
    collision: int  # 1 when the open hand at the nominal grasp intersects the scene
    successes: int
    trials: int  # trials actually run (0 for a colliding grasp)

    @property
    def robustness(self) -> float:
        return self.successes / self.trials if self.trials else 0.0


def _axis_angle(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def close_and_lift(scene: Scene, gripper: Gripper, target: int | None, lift_speed: float = LIFT_SPEED) -> TrialResult:
    """Close the fingers where the hand is, lift ``LIFT`` m, hold 0.1 s: the outcome (``target`` None: any object up)."""
    z0 = np.array([b.pos_quat()[0][2] for b in scene.bodies])
    width = gripper.close()
    if width < 0.001:
        return TrialResult(Outcome.EMPTY, width, (), 0.0)
    T = gripper.T_world_tcp
    gripper.move_linear(Pose(T.R, T.t + np.array([0.0, 0.0, LIFT])), speed=lift_speed)
    scene.world.step(24)  # 0.1 s hold: a slipping object gets time to fall
    rise = np.array([b.pos_quat()[0][2] for b in scene.bodies]) - z0
    lifted = tuple(int(i) for i in np.nonzero(rise >= LIFT_SUCCESS)[0])
    ok = (target in lifted) if target is not None else bool(lifted)
    r = float(rise[target]) if target is not None else float(rise.max(initial=0.0))
    return TrialResult(Outcome.SUCCESS if ok else Outcome.SLIPPED, width, lifted, r)


def run_trial(scene: Scene, gripper: Gripper, T_world_grasp: Pose, target: int | None = None,
              lift_speed: float = LIFT_SPEED) -> TrialResult:
    """Place the open hand at the grasp, close, lift. The caller restores the world in between."""
    gripper.reset(T_world_grasp)
    if gripper.in_collision():
        return TrialResult(Outcome.COLLISION, float(gripper.width), (), 0.0)
    return close_and_lift(scene, gripper, target, lift_speed)


def _stop_force(stop: str) -> float | None:
    if stop not in APPROACH_STOPS:
        raise ValueError(f"approach_stop: expected one of {sorted(APPROACH_STOPS)}, got {stop!r}")
    return APPROACH_STOPS[stop]


def approach_blocked(gripper: Gripper, T_world_grasp: Pose, stop: str = "contact") -> bool:
    """The cell's approach: the open hand at the pre-grasp pose (``PREGRASP_BACKOFF`` behind, along
    -z), then a straight line to the grasp. True when the pre-grasp pose is in collision or a
    contact (``stop``, one of ``APPROACH_STOPS``) stops the line (the hand is left where it stopped)."""
    min_force = _stop_force(stop)
    gripper.reset(T_world_grasp @ Pose(np.eye(3), np.array([0.0, 0.0, -PREGRASP_BACKOFF])))
    return gripper.in_collision() or not gripper.move_linear(T_world_grasp, speed=0.2, abort_on_contact=True,
                                                             min_force=min_force)


def execute_grasp(scene: Scene, gripper: Gripper, T_world_grasp: Pose, target: int | None = None,
                  approach_stop: str = "contact") -> TrialResult:
    """Pre-grasp, straight approach, close, lift (what a robot does). ``lifted`` lists the objects
    that came up, so a clutter-removal loop can remove them."""
    if approach_blocked(gripper, T_world_grasp, approach_stop):
        return TrialResult(Outcome.COLLISION, float(gripper.width), (), 0.0)
    return close_and_lift(scene, gripper, target)


def perturb(rng: np.random.Generator, T: Pose, cfg: Perturbation = PERTURBATION) -> tuple[Pose, float, float]:
    """One draw: (perturbed grasp, density kg/m^3, lateral friction)."""
    dR = _axis_angle(rng.normal(0.0, cfg.sigma_r, size=3))
    T_p = Pose(T.R @ dR, T.t + rng.normal(0.0, cfg.sigma_t, size=3))
    density = float(np.clip(rng.normal(NOMINAL_DENSITY, cfg.sigma_density), *cfg.density_clip))
    mu = float(np.clip(rng.normal(NOMINAL_FRICTION, cfg.sigma_friction), *cfg.friction_clip))
    return T_p, density, mu


def frozen_bodies(scene: Scene, T_world_grasp: Pose, target: int, distance: float) -> list[int]:
    """Indices of the bodies a trial makes static: all but ``target`` whose AABB is farther than
    ``distance`` m from the TCP. Bodies far from the grasp cannot take part in it; static, their
    resting contacts leave every physics step (most of a step's cost in clutter)."""
    out = []
    for i, b in enumerate(scene.bodies):
        lo, hi = b.aabb()
        gap = np.maximum(np.maximum(lo - T_world_grasp.t, T_world_grasp.t - hi), 0.0)
        if i != target and float(np.linalg.norm(gap)) > distance:
            out.append(i)
    return out


def label_grasp(scene: Scene, gripper: Gripper, T_world_grasp: Pose, target: int, rng: np.random.Generator,
                state_id: int, n_trials: int = 25, early_stop: int = 0, cfg: Perturbation = PERTURBATION,
                protocol: LabelProtocol = PROTOCOLS["full"]) -> Label:
    """Collision label + success count (see module docstring). ``state_id`` is a ``World.save_state``
    of the settled scene with the gripper loaded; it is restored before every trial.

    ``early_stop = k > 0`` stops after the first k trials when they all agree (all succeeded or all
    failed) and reports k trials: a throughput option, its agreement with the full protocol is
    measured (data/README.md), never assumed. ``protocol``: how the trials run (``LabelProtocol``);
    every protocol draws the same perturbations, trial by trial."""
    if n_trials < 1:
        raise ValueError(f"n_trials: expected >= 1, got {n_trials}")
    if not (0 <= early_stop <= n_trials):
        raise ValueError(f"early_stop: expected 0..n_trials, got {early_stop}")
    scene.world.restore_state(state_id)
    gripper.reset(T_world_grasp)
    if gripper.in_collision():
        return Label(1, 0, 0)
    body = scene.bodies[target]
    info = scene.spec.objects[target]
    from sim.objects import load_object_set

    volume = load_object_set(scene.spec.object_set).info(info.object_id).volume * info.scale ** 3
    frozen = []
    for i in frozen_bodies(scene, T_world_grasp, target, protocol.freeze_distance):
        b = scene.bodies[i]
        frozen.append((b, b.dynamics()["mass"]))
        b.set_dynamics(mass=0.0)
    stops = {n: (lo, hi) for n, lo, hi in protocol.checkpoints if n <= n_trials}
    if early_stop:
        stops[early_stop] = (0, early_stop)
    succ, ran = 0, n_trials
    try:
        for k in range(n_trials):
            T_p, density, mu = perturb(rng, T_world_grasp, cfg)
            scene.world.restore_state(state_id)
            body.set_dynamics(mass=density * volume, lateralFriction=mu, spinningFriction=SPIN_PER_LATERAL * mu)
            succ += run_trial(scene, gripper, T_p, target, protocol.lift_speed).outcome == Outcome.SUCCESS
            lo_hi = stops.get(k + 1)
            if lo_hi is not None and k + 1 < n_trials and (succ <= lo_hi[0] or succ >= lo_hi[1]):
                ran = k + 1
                break
    finally:
        # Dynamics are not part of a saved state: put the nominal values back for whoever comes next.
        body.set_dynamics(mass=NOMINAL_DENSITY * volume, lateralFriction=NOMINAL_FRICTION,
                          spinningFriction=SPIN_PER_LATERAL * NOMINAL_FRICTION)
        for b, m in frozen:
            b.set_dynamics(mass=m)
        scene.world.restore_state(state_id)
    return Label(0, succ, ran)
