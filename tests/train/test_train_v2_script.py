"""model/weights/train_v2.sh keeps a run resumable across fresh clones: ``persist`` copies a run's
resumable state into the tracked folder, ``restore`` brings it back where ``runs/`` is missing,
and never overwrites a run that is there."""
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np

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
    (run / "table3_v2val.json").write_text('[{"auroc": 0.8}]')  # c_eval's, so a fresh clone skips the eval
    (run / "selection" / "step-0000020").mkdir(parents=True)  # the cell's episode logs of selection
    (run / "selection" / "step-0000020" / "isolated-a-000.msgpack").write_bytes(b"episode")
    (run / "selection" / "server-logs").mkdir()
    (run / "selection" / "server-logs" / "server-1.log").write_text("uvicorn ...")
    (run / "cell" / "pybullet" / "early_fusion_c" / "cem").mkdir(parents=True)  # c_eval's cell episodes
    (run / "cell" / "pybullet" / "early_fusion_c" / "cem" / "isolated-b-000.msgpack").write_bytes(b"cell-episode")
    (run / "cell" / "pybullet" / "server-logs").mkdir()
    (run / "cell" / "pybullet" / "server-logs" / "server-2.log").write_text("uvicorn ...")
    assert _run(tmp_path, "persist", "equigqnet", "graspgen").returncode == 0
    kept = tmp_path / "persist" / "equigqnet"
    assert (kept / "last.pt").read_bytes() == b"state-at-step-40"
    assert (kept / "candidates" / "step-0000020.pt").read_bytes() == b"weights-20"
    assert (kept / "selection" / "step-0000020" / "isolated-a-000.msgpack").read_bytes() == b"episode"
    assert not (kept / "selection" / "server-logs").exists()  # servers' logs are not state
    assert (kept / "cell" / "pybullet" / "early_fusion_c" / "cem" / "isolated-b-000.msgpack").read_bytes() == \
        b"cell-episode"
    assert not (kept / "cell" / "pybullet" / "server-logs").exists()
    assert not (tmp_path / "persist" / "graspgen").exists()  # a model with no run persists nothing

    subprocess.run(["rm", "-r", str(tmp_path / "runs")], check=True)  # the fresh clone
    r = _run(tmp_path, "restore", "equigqnet")
    assert r.returncode == 0 and "restored equigqnet" in r.stdout
    assert (run / "last.pt").read_bytes() == b"state-at-step-40"
    assert (run / "metrics.jsonl").read_text() == '{"seen_grasps": 4000}\n'
    assert (run / "table3_v2val.json").read_text() == '[{"auroc": 0.8}]'
    assert (run / "selection" / "step-0000020" / "isolated-a-000.msgpack").read_bytes() == b"episode"

    # a run that exists is newer than the persisted copy: restore leaves it alone
    (run / "last.pt").write_bytes(b"state-at-step-60")
    r = _run(tmp_path, "restore", "equigqnet")
    assert r.returncode == 0 and "restored" not in r.stdout
    assert (run / "last.pt").read_bytes() == b"state-at-step-60"


def test_keep_commits_the_persisted_state_until_the_size_limit(tmp_path):
    """`keep 0` persists and commits once; it refuses a commit that would take the diffs since
    KEEP_BASE past KEEP_MAX_MIB (a session's submission is refused whole past 256 MiB)."""
    repo = tmp_path / "clone"
    (repo / "model" / "weights").mkdir(parents=True)
    shutil.copy(SCRIPT, repo / "model" / "weights" / "train_v2.sh")
    ident = {"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@example.org", "GIT_COMMITTER_NAME": "t",
             "GIT_COMMITTER_EMAIL": "t@example.org"}
    env = {"PATH": os.environ["PATH"], "HOME": str(tmp_path), **ident, "RUNS": str(tmp_path / "runs"),
           "PERSIST": "model/weights/v2_progress", "EQ": "false", "KEEP_MAX_MIB": "1"}

    def git(*a):
        return subprocess.run(["git", *a], cwd=repo, env=env, check=True, capture_output=True, text=True).stdout

    git("init", "-q")
    git("add", "-A")
    git("commit", "-qm", "base")
    base = git("rev-parse", "HEAD").strip()
    run = tmp_path / "runs" / "pointnetgpd_published"
    run.mkdir(parents=True)
    rng = np.random.default_rng(0)
    (run / "last.pt").write_bytes(rng.bytes(300_000))  # incompressible, like a state dict

    keep = ["bash", str(repo / "model" / "weights" / "train_v2.sh"), "keep", "0"]
    r = subprocess.run(keep, env={**env, "KEEP_BASE": base}, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "committed" in r.stdout and "not committed" not in r.stdout, r.stdout + r.stderr
    kept = repo / "model" / "weights" / "v2_progress" / "pointnetgpd_published" / "last.pt"
    git("cat-file", "-e", "HEAD:model/weights/v2_progress/pointnetgpd_published/last.pt")  # raises if absent
    head = git("rev-parse", "HEAD").strip()
    assert head != base

    # a new state: its binary diff carries both versions (~0.75 MB), past the 1 MiB since base
    (run / "last.pt").write_bytes(rng.bytes(300_000))
    r = subprocess.run(keep, env={**env, "KEEP_BASE": base}, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "not committed: 1 MiB" in r.stdout, r.stdout + r.stderr
    assert git("rev-parse", "HEAD").strip() == head  # nothing committed
    assert git("diff", "--cached", "--name-only") == ""  # and nothing left staged
    assert kept.read_bytes() == (run / "last.pt").read_bytes()  # the copy is persisted on disk all the same


def test_c_eval_refuses_an_unfinished_run_and_picks_the_lowest_val_loss(tmp_path):
    """`c_eval` stops with a message while (c) has no final.pt; once it has, it copies the candidate
    of the lowest v2 validation loss to selected.pt before it evaluates (EQ=false stops it there)."""
    import sys

    run = tmp_path / "runs" / "early_fusion_c"
    (run / "candidates").mkdir(parents=True)
    (run / "last.pt").write_bytes(b"state")
    env = {"PATH": "/usr/bin:/bin", "RUNS": str(tmp_path / "runs"), "PERSIST": str(tmp_path / "persist"),
           "PY": sys.executable, "EQ": "false"}
    r = subprocess.run(["bash", str(SCRIPT), "c_eval"], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "has not finished training" in r.stdout and not (run / "selected.pt").exists()
    for step, loss in ((499, 0.61), (999, 0.55), (1148, 0.58)):
        (run / "candidates" / f"step-{step:07d}.pt").write_bytes(f"weights-{step}".encode())
        with open(run / "metrics.jsonl", "a") as fh:
            fh.write(f'{{"step": {step}, "val_loss": {loss}, "auroc": 0.9}}\n')
    (run / "final.pt").write_bytes(b"weights-1148")
    r = subprocess.run(["bash", str(SCRIPT), "c_eval"], env=env, capture_output=True, text=True, timeout=60)
    assert "selected" in r.stdout and "step-0000999.pt" in r.stdout, r.stdout + r.stderr
    assert (run / "selected.pt").read_bytes() == b"weights-999"
    assert r.returncode != 0  # EQ=false: the evaluation after the pick fails, as a missing equigq would
