"""Building blocks for the replay harness (issue 7): isolated and cluttered scenes from the
object splits, and removal of objects a grasp lifted or that left the workspace.

These compose ``scene`` and ``trial``; they decide no label, so the dataset's label code hash
(``sim.dataset.LABEL_CODE``) does not cover them.
"""
from __future__ import annotations

import numpy as np

from sim.objects import load_object_set
from sim.scene import KEEP_HALF, Scene, SceneSpec, generate_scene
from sim.trial import TrialResult

__all__ = ["isolated_scene", "cluttered_scene", "remove_lifted", "remove_out_of_workspace", "remaining"]


def isolated_scene(object_id: str, seed: int, object_set: str = "pybullet") -> SceneSpec:
    """One object dropped in a random pose (paper, isolated protocol), settled."""
    return generate_scene(seed, [object_id], n_objects=1, object_set=object_set)


def cluttered_scene(seed: int, split: str = "test", n_objects: int = 5, object_set: str = "pybullet") -> SceneSpec:
    """``n_objects`` (paper: 5) objects of ``split`` dropped and settled. Objects that rolled out
    of the workspace are not in the spec, so a spec may hold fewer."""
    ids = load_object_set(object_set).usable_ids(split)
    return generate_scene(seed, ids, n_objects=n_objects, object_set=object_set)


#: removed objects are parked (static, no collisions) this far below the table, so that
#: ``scene.bodies[i]`` keeps meaning spec object ``i`` and nothing else needs to know.
_PARK_Z = -10.0


def _remove(scene: Scene, indices: list[int]) -> None:
    from model.pose import Pose

    for i in indices:
        b = scene.bodies[i]
        b.set_dynamics(mass=0.0)
        scene.world.p.setCollisionFilterGroupMask(b.uid, -1, 0, 0)
        b.set_pose(Pose(np.eye(3), np.array([3.0 * i, 0.0, _PARK_Z])))


def remove_lifted(scene: Scene, result: TrialResult) -> list[int]:
    """Remove every object the grasp lifted; returns their indices."""
    _remove(scene, list(result.lifted))
    return list(result.lifted)


def remove_out_of_workspace(scene: Scene, half: float = KEEP_HALF) -> list[int]:
    """Remove objects that left |x|, |y| <= ``half`` m or fell below the table; returns their indices."""
    gone = []
    for i in remaining(scene):
        p, _ = scene.bodies[i].pos_quat()
        if abs(p[0]) > half or abs(p[1]) > half or p[2] < -0.05:
            gone.append(i)
    _remove(scene, gone)
    return gone


def remaining(scene: Scene) -> list[int]:
    """Indices of objects still in the world."""
    return [i for i, b in enumerate(scene.bodies) if b.pos_quat()[0][2] > _PARK_Z / 2]
