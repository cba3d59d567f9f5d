"""model/weights/train_v2.sh keeps a run resumable across fresh clones: ``persist`` copies a run's
resumable state into the tracked folder, ``restore`` brings it back where ``runs/`` is missing,
and never overwrites a run that is there."""
import subprocess
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "model" / "weights" / "train_v2.sh"


def _run(tmp_path: Path, *steps: str) -> subprocess.CompletedProcess:
    env = {"PATH": "/usr/bin:/bin", "RUNS": str(tmp_path / "runs"), "PERSIST": str(tmp_path / "persist")}
    return subprocess.run(["bash", str(SCRIPT), *steps], env=env, capture_output=True, text=True, timeout=60)


def test_persist_then_restore_on_a_fresh_clone(tmp_path):
    run = tmp_path / "runs" / "equigqnet"
    (run / "candidates").mkdir(parents=True)
    (run / "last.pt").write_bytes(b"state-at-step-40")
    (run / "candidates" / "step-0000020.pt").write_bytes(b"weights-20")
    (run / "metrics.jsonl").write_text('{"seen_grasps": 4000}\n')
    (run / "selection" / "step-0000020").mkdir(parents=True)  # the cell's episode logs of selection
    (run / "selection" / "step-0000020" / "isolated-a-000.msgpack").write_bytes(b"episode")
    (run / "selection" / "server-logs").mkdir()
    (run / "selection" / "server-logs" / "server-1.log").write_text("uvicorn ...")
    assert _run(tmp_path, "persist", "equigqnet", "graspgen").returncode == 0
    kept = tmp_path / "persist" / "equigqnet"
    assert (kept / "last.pt").read_bytes() == b"state-at-step-40"
    assert (kept / "candidates" / "step-0000020.pt").read_bytes() == b"weights-20"
    assert (kept / "selection" / "step-0000020" / "isolated-a-000.msgpack").read_bytes() == b"episode"
    assert not (kept / "selection" / "server-logs").exists()  # servers' logs are not state
    assert not (tmp_path / "persist" / "graspgen").exists()  # a model with no run persists nothing

    subprocess.run(["rm", "-r", str(tmp_path / "runs")], check=True)  # the fresh clone
    r = _run(tmp_path, "restore", "equigqnet")
    assert r.returncode == 0 and "restored equigqnet" in r.stdout
    assert (run / "last.pt").read_bytes() == b"state-at-step-40"
    assert (run / "metrics.jsonl").read_text() == '{"seen_grasps": 4000}\n'
    assert (run / "selection" / "step-0000020" / "isolated-a-000.msgpack").read_bytes() == b"episode"

    # a run that exists is newer than the persisted copy: restore leaves it alone
    (run / "last.pt").write_bytes(b"state-at-step-60")
    r = _run(tmp_path, "restore", "equigqnet")
    assert r.returncode == 0 and "restored" not in r.stdout
    assert (run / "last.pt").read_bytes() == b"state-at-step-60"
