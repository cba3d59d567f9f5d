"""Settings: environment parsing, fail-fast validation, secrets masked."""
from __future__ import annotations

import pytest
from pydantic import ValidationError

from service.settings import Settings


def test_env_parsing(monkeypatch):
    monkeypatch.setenv("EQUIGQ_API_KEYS", " key-one-123 , key-two-456 ")
    monkeypatch.setenv("EQUIGQ_SESSION_TTL_S", "5")
    monkeypatch.setenv("EQUIGQ_QUEUE_SIZE", "3")
    s = Settings()
    assert [k.get_secret_value() for k in s.api_keys] == ["key-one-123", "key-two-456"]
    assert s.session_ttl_s == 5 and s.queue_size == 3 and s.auth_enabled
    shown = s.public_dict()
    assert shown["api_keys"] == ["***", "***"] and "key-one" not in repr(shown) and "key-one" not in repr(s)


@pytest.mark.parametrize("env, value", [
    ("EQUIGQ_SESSION_TTL_S", "0"), ("EQUIGQ_QUEUE_SIZE", "0"), ("EQUIGQ_MAX_POSES", "9999"),
    ("EQUIGQ_API_KEYS", "short"), ("EQUIGQ_WEIGHTS", "/no/such/file.pt"), ("EQUIGQ_LOG_LEVEL", "loud"),
    ("EQUIGQ_PRECISION", "fp16"),
])
def test_bad_values_fail_fast(monkeypatch, env, value):
    monkeypatch.setenv(env, value)
    with pytest.raises(ValidationError) as e:
        Settings()
    assert env.removeprefix("EQUIGQ_").lower() in str(e.value)


def test_auth_off_by_default(monkeypatch):
    monkeypatch.delenv("EQUIGQ_API_KEYS", raising=False)
    assert not Settings().auth_enabled


def test_service_never_imports_sim():
    """The service is deployable without the simulator (pybullet stays out of the process)."""
    import subprocess
    import sys

    from tests.service.helpers import ROOT

    code = ("import sys, service.main, service.jobs, planners, model.evaluator; "
            "bad = [m for m in sys.modules if m == 'sim' or m.startswith('sim.') or m == 'pybullet']; "
            "print(bad)")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr


def test_weights_must_be_a_checkpoint_file(tmp_path):
    f = tmp_path / "w.bin"
    f.write_bytes(b"x")
    with pytest.raises(ValidationError):
        Settings(weights=f)
