"""Children that end with their parent (sim/lifetime.py): the data generator's pool workers and the
replay cell's local server, when the process that started them is killed outright."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import psutil
import pytest

from sim.lifetime import die_with_parent

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl(PR_SET_PDEATHSIG) is Linux's")


def _children_after_kill(script: str, want: int, ready: Path | None = None, timeout: float = 120.0
                         ) -> tuple[list[int], list[int]]:
    """Run ``script`` (it starts ``want`` descendants that would run for minutes), SIGKILL it once they
    are up (and ``ready`` exists, when given); -> (their pids, those still alive 10 s later)."""
    parent = subprocess.Popen([sys.executable, "-c", textwrap.dedent(script)], cwd=ROOT)
    try:
        deadline = time.monotonic() + timeout
        kids: list[psutil.Process] = []
        while time.monotonic() < deadline:
            kids = [k for k in psutil.Process(parent.pid).children(recursive=True)
                    if "resource_tracker" not in " ".join(k.cmdline())]
            if len(kids) >= want and (ready is None or ready.exists()):
                break
            assert parent.poll() is None, f"the parent exited early with {parent.returncode}"
            time.sleep(0.2)
        assert len(kids) >= want, f"only {len(kids)} of {want} children started"
        time.sleep(3.0)  # past the children's start-up, where the death signal is armed
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        gone, alive = psutil.wait_procs(kids, timeout=10)
        return [k.pid for k in kids], [k.pid for k in alive]
    finally:
        if parent.poll() is None:
            parent.kill()


def test_pool_workers_end_with_the_generator(tmp_path):
    # two workers busy on shards that would take a minute each; the parent dies with SIGKILL
    pids, alive = _children_after_kill(f"""
        import time
        from sim.dataset import run_shards
        man = {{"shards": {{}}, "totals": {{"n_grasps": 0}}}}
        run_shards({str(tmp_path)!r}, man, [0, 1], 2, lambda k: (time.sleep, (60,)), workers=2, progress=False)
        """, want=2)
    for p in alive:
        os.kill(p, signal.SIGKILL)
    assert len(pids) == 2 and alive == [], f"workers {alive} outlived the generator"


@pytest.mark.slow
def test_local_server_ends_with_the_replay_process(tmp_path):
    pids, alive = _children_after_kill(f"""
        import time
        from clients.replay.server import local_server
        with local_server({{"EQUIGQ_WARMUP": "false"}}, log_dir={str(tmp_path)!r}) as srv:
            open({str(tmp_path / "ready")!r}, "w").close()
            time.sleep(600)
        """, want=1, ready=tmp_path / "ready", timeout=240)
    for p in alive:
        os.kill(p, signal.SIGKILL)
    assert alive == [], f"server {alive} outlived the replay process"


def test_die_with_parent_checks_its_argument():
    with pytest.raises(ValueError, match="parent_pid"):
        die_with_parent(0)


def test_an_orphan_at_start_up_is_signalled_at_once():
    # the parent already gone when the child arms the signal: the child gets it anyway
    child = subprocess.run([sys.executable, "-c", "import time; from sim.lifetime import die_with_parent; "
                            "die_with_parent(1 << 22); time.sleep(30)"], cwd=ROOT, timeout=20)
    assert child.returncode == -signal.SIGTERM
