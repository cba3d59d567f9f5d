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
])
def test_bad_values_fail_fast(monkeypatch, env, value):
    monkeypatch.setenv(env, value)
    with pytest.raises(ValidationError) as e:
        Settings()
    assert env.removeprefix("EQUIGQ_").lower() in str(e.value)


def test_auth_off_by_default(monkeypatch):
    monkeypatch.delenv("EQUIGQ_API_KEYS", raising=False)
    assert not Settings().auth_enabled
