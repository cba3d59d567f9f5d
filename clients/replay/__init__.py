"""The replay harness (issue 7): a simulated robot cell that observes, asks the running service
for a grasp through the SDK, executes it in PyBullet and scores the outcome — the paper's
simulation protocol (CONVENTIONS.md, "Evaluation protocol").

==============  ==========================================================================
``episode``     ``run_episode`` (render -> /encode -> /plan -> execute -> remove), logs,
                ``replay_episode`` (no server; same clouds, same outcomes), ``resend_episode``
``suite``       the isolated and cluttered settings as seeded episode lists; ``run_suite``
``stats``       GSR / DR ratios and their cluster-bootstrap standard errors
``report``      logs -> table rows, markdown + JSON
``figure``      PNG of one attempt (cloud, crops, executed grasp)
``view``        the service's session-viewer page for a logged episode (one observation per attempt)
``server``      ``local_server``: ``equigq serve`` in a child process on a free loopback port
==============  ==========================================================================

The harness imports ``sim`` (PyBullet) and the SDK, never torch: the model is reached over HTTP
only. ``equigq replay --help`` is the command line.
"""
from __future__ import annotations

from clients.replay.episode import (EpisodeConfig, PlannerConfig, ReplayMismatch, load_log, replay_episode,
                                    resend_episode, run_episode, save_log)
from clients.replay.stats import cluster_bootstrap_se, exact_cluster_bootstrap_se

__all__ = ["EpisodeConfig", "PlannerConfig", "ReplayMismatch", "run_episode", "save_log", "load_log",
           "replay_episode", "resend_episode", "cluster_bootstrap_se", "exact_cluster_bootstrap_se"]
