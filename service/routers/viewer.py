"""The session viewer: ``POST /sessions/{id}/view-token`` (authenticated) and the page it opens,
``GET /sessions/{id}/view`` (``service/viewer.py``)."""
from __future__ import annotations

import secrets
from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import HTMLResponse

from service.deps import ApiKey, SettingsDep, StoreDep, WorkerDep, key_accepted
from service.errors import Unauthorized
from service.routers._responses import errors
from service.schemas import ViewTokenResponse
from service.viewer import page_data, render_page

router = APIRouter(tags=["viewer"])


@router.post("/sessions/{session_id}/view-token", operation_id="view_token", response_model=ViewTokenResponse,
             dependencies=[ApiKey], responses=errors(401, 404))
async def view_token(session_id: str, request: Request, store: StoreDep) -> ViewTokenResponse:
    """A short-lived token that opens this session's viewer page in a browser, which cannot send
    X-API-Key; `path` is the page's URL path with the token."""
    store.get(session_id, touch=False)
    token, ttl = request.app.state.view_tokens.issue(session_id)
    return ViewTokenResponse(token=token, path=f"/sessions/{session_id}/view?token={token}", expires_in_s=ttl)


@router.get("/sessions/{session_id}/view", operation_id="view_session", response_class=HTMLResponse,
            responses={**errors(401, 404, 422, json=True), 200: {"content": {"text/html": {}},
                                                 "description": "self-contained HTML page (no external requests)"}})
async def view_session(session_id: str, request: Request, settings: SettingsDep, store: StoreDep,
                       worker: WorkerDep, token: Annotated[str | None, Query(max_length=200)] = None) -> HTMLResponse:
    """The session's cloud (coloured by instance), crop spheres and the last plan's grasps (gripper
    wireframes coloured by score, the best highlighted); drag to orbit, wheel to zoom. With API
    keys on: `?token=` from POST /sessions/{id}/view-token, or the X-API-Key header."""
    if settings.auth_enabled and not (request.app.state.view_tokens.valid(session_id, token)
                                      or key_accepted(settings, request.headers.get("x-api-key"))):
        raise Unauthorized("token: missing, expired or not for this session; get one from POST "
                           f"/sessions/{session_id}/view-token", field="token")
    s = store.get(session_id, touch=False)  # looking at a session does not keep it alive
    r_c = worker.evaluator.crop_radius if worker.evaluator is not None else 0.1
    nonce = secrets.token_urlsafe(12)
    html = render_page(page_data(s, r_c), nonce)
    return HTMLResponse(html, headers={
        # the page may run its own inline script and nothing else: no network, no frames
        "Content-Security-Policy": f"default-src 'none'; script-src 'nonce-{nonce}'; style-src 'nonce-{nonce}'; "
                                   "img-src data:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'",
        # the token is in the URL: keep it out of caches and Referer headers
        "Cache-Control": "no-store", "Referrer-Policy": "no-referrer"})
