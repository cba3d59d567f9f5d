"""PyBullet simulation and the synthetic grasp dataset (experiment.tex, "Synthetic Training Data").

Modules, in data-flow order (each imports only those above it; none imports torch):

==================  =====================================================================
``world``           ``World`` (owns one ``BulletClient``, DIRECT), ``Body``, ``Camera``, ``CameraSpec``
``gripper``         ``Gripper(world)``: floating Panda hand, TCP frame of CONVENTIONS.md
``objects``         object sets (pybullet_data, mesh folders + V-HACD), fixed splits, scaling rule
``scene``           ``SceneSpec`` (JSON, re-creates the world exactly), ``generate_scene``, ``build_scene``
``grasps``          antipodal / approach samplers, near-miss and CEM-shaped kinds, the mixes
                    (``MIXES``: the paper's 50/25/25, data v2's); CEM-shaped uses ``planners``
``trial``           ``execute_grasp``, ``run_trial``, ``label_grasp`` (robustness + collision label)
``clutter``         helpers for the replay harness: isolated / cluttered scenes, remove lifted objects
``dataset``         sharded, resumable generation; ``load_dataset``, ``verify``, ``stats``, ``render_scene``
``agreement``       measures cheaper labelling rules against the full 25-trial protocol
``visualize``       PNG of a stored scene: cloud + grasps coloured by robustness (``equigq data show``)
``lifetime``        ``die_with_parent``: pool workers and local servers end with the process that started them
==================  =====================================================================

Typical use (replay harness)::

    scene = build_scene(spec); gripper = Gripper(scene.world)
    cloud = scene.render()                      # (N,3) world points in the workspace box, table included;
                                                # labels = object index, -1 for the table
    result = execute_grasp(scene, gripper, T_world_grasp)
    remove_lifted(scene, result)

``import sim`` is cheap: submodules are imported where they are used.
"""
