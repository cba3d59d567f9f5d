"""``replay rejudge``: an isolated log's grasp executed again with the other approach-stop rule (real
PyBullet; the server only plans the logged episode). A finger passing 0.5 mm outside a 5 cm cube is a collision for ``contact``
and a lift for ``force``; rejudging back gives the logged outcome; cluttered logs are refused."""
from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from cli import app
from clients import GraspClient
from clients.replay import EpisodeConfig, PlannerConfig, load_log, run_episode, save_log
from clients.replay.episode import rejudge_episode
from clients.replay.server import local_server
from sim.scene import SceneSpec
from sim.world import CameraSpec
from tests.replay.test_episode import CEM
from tests.service.helpers import tiny_checkpoint
from tests.sim.conftest import BOX, top_down


@pytest.fixture(scope="module")
def graze_log(tmp_path_factory):
    """A real isolated episode on the cube (tiny checkpoint, real server and planner), its executed
    grasp then swapped for one whose finger passes 0.5 mm outside the cube."""
    w = tiny_checkpoint(tmp_path_factory.getbasetemp() / "tiny-rejudge.pt")
    spec = SceneSpec(seed=0, object_set="pybullet", objects=(BOX,), camera=CameraSpec())
    with local_server({"EQUIGQ_WEIGHTS": str(w), "EQUIGQ_WARMUP": "false"},
                      log_dir=tmp_path_factory.mktemp("server")) as srv, GraspClient(srv.url) as c:
        log = run_episode(c, spec, EpisodeConfig("isolated", PlannerConfig("cem", CEM)), episode_id="isolated-graze")
    att = log["attempts"][0]
    assert att["grasp"] is not None, att["outcome"]
    att["grasp"] = top_down(0.02, x=0.0135).matrix.astype(np.float32)
    att.update(outcome="collision", lifted=[])
    log.update(successes=0, removed=0)
    return log


def test_a_graze_is_a_collision_for_contact_and_a_lift_for_force(graze_log):
    force = rejudge_episode(graze_log, "force")
    assert force["attempts"][0]["outcome"] == "success" and force["attempts"][0]["lifted"] == [0]
    assert (force["successes"], force["removed"]) == (1, 1)
    assert force["config"]["approach_stop"] == "force" and force["rejudged_from"] == "contact"
    back = rejudge_episode(force, "contact")
    assert back["attempts"][0]["outcome"] == "collision" and back["successes"] == 0
    assert graze_log["attempts"][0]["outcome"] == "collision"  # the source log is not touched


def test_rejudge_refuses_cluttered_logs_and_the_cli_skips_them(graze_log, tmp_path):
    clut = {**graze_log, "kind": "cluttered", "episode": "cluttered-x"}
    with pytest.raises(ValueError, match="log: rejudge takes isolated"):
        rejudge_episode(clut, "force")
    save_log(graze_log, tmp_path / "src" / "a.msgpack")
    save_log(clut, tmp_path / "src" / "b.msgpack")
    r = CliRunner().invoke(app, ["replay", "rejudge", str(tmp_path / "src"), "--out", str(tmp_path / "out"),
                                 "--approach-stop", "force"])
    assert r.exit_code == 0, r.output
    assert "1 isolated logs rejudged with 'force', 1 outcomes changed; 1 cluttered" in r.output
    assert load_log(tmp_path / "out" / "a.msgpack")["attempts"][0]["outcome"] == "success"
    assert not (tmp_path / "out" / "b.msgpack").exists()
    r = CliRunner().invoke(app, ["replay", "rejudge", str(tmp_path / "src"), "--out", str(tmp_path / "o2"),
                                 "--approach-stop", "push"])
    assert r.exit_code == 2 and "--approach-stop" in r.output


def test_the_harness_names_the_simulators_approach_stop_rules():
    from clients.replay.episode import APPROACH_STOPS
    from sim.trial import APPROACH_STOPS as SIM

    assert APPROACH_STOPS == tuple(SIM) and SIM["contact"] is None and SIM["force"] == 0.0


def test_the_harness_names_the_simulators_settles():
    from clients.replay.episode import SCENE_SETTLES
    from sim.scene import SETTLES

    assert SCENE_SETTLES == SETTLES
