"""A resumed suite does not settle again an episode that had nothing to evaluate."""
from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

from clients.replay.suite import run_suite, skipped_marker


@dataclass
class EmptyEpisode:
    """An episode whose scene came out empty (every object rolled off while settling)."""

    episode_id: str = "isolated-x-000"
    cluster: str = "x"
    kind: str = "isolated"
    made: int = 0

    def make(self):
        self.made += 1
        return SimpleNamespace(objects=())


def test_an_empty_episode_is_remembered_and_not_rebuilt(tmp_path):
    ep = EmptyEpisode()
    assert list(run_suite(None, [ep], lambda kind: None, tmp_path)) == []
    marker = skipped_marker(tmp_path / f"{ep.episode_id}.msgpack")
    assert ep.made == 1 and marker.exists() and not (tmp_path / f"{ep.episode_id}.msgpack").exists()
    assert list(run_suite(None, [ep], lambda kind: None, tmp_path)) == []
    assert ep.made == 1  # the marker answered: no second settle
