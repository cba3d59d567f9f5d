"""Python SDK of the grasp-scoring service: ``GraspClient`` (sync) and ``AsyncGraspClient``.

numpy in, numpy out; msgpack with raw float32 arrays on the wire by default (``binary=False``
for JSON). Importable without torch: nothing here imports the model.
"""
from __future__ import annotations

from clients.async_client import AsyncGraspClient
from clients.client import GraspClient
from clients.errors import (BadRequest, ConnectionFailed, DeadlineExceeded, EquiGQError, InvalidInput, NoCrops,
                            NotFound, NotReady, Overloaded, PayloadTooLarge, RequestTimeout, ServerError,
                            SessionNotFound, ShuttingDown, StoreUnavailable, Timeout, TransportError, Unauthorized, UnsupportedMediaType)
from clients.types import CropInfo, Grasp, Plan, Scores, ServerInfo, Session, SessionInfo

__all__ = [
    "GraspClient", "AsyncGraspClient",
    "Session", "SessionInfo", "CropInfo", "Scores", "Grasp", "Plan", "ServerInfo",
    "EquiGQError", "InvalidInput", "NoCrops", "SessionNotFound", "Overloaded", "NotReady", "StoreUnavailable", "ShuttingDown",
    "PayloadTooLarge", "Unauthorized", "UnsupportedMediaType", "NotFound", "BadRequest", "RequestTimeout",
    "DeadlineExceeded", "ServerError", "TransportError", "ConnectionFailed", "Timeout",
]
