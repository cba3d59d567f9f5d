"""One router per concern; ``api_router`` collects them (FastAPI full-stack template layout)."""
from __future__ import annotations

from fastapi import APIRouter

from service.routers import grasps, operations, sessions, viewer

api_router = APIRouter()
api_router.include_router(sessions.router)
api_router.include_router(grasps.router)
api_router.include_router(operations.router)
api_router.include_router(viewer.router)

__all__ = ["api_router"]
