"""The session viewer: one self-contained HTML page per session (``GET /sessions/{id}/view``).

The page carries its data inline (the session's observed cloud, coloured by instance, the crop
spheres, the last plan's grasps as gripper wireframes) and draws it with plain Canvas 2D and a
small hand-written perspective projection (``viewer.html``): no library, no CDN, no WebGL, so it
opens offline and in a headless browser alike.

A person opening a link cannot send ``X-API-Key``, so with keys on the page is opened with a view
token: ``POST /sessions/{id}/view-token`` (authenticated) returns one, an HMAC of the session id
and an expiry under a secret made per server process (sessions live in one process too, so a token
needs to outlive neither). The token shows one session's page until it expires and nothing else;
the API key never appears in a URL.
"""
from __future__ import annotations

import base64
import hashlib
import hmac
import json
import secrets
import time
from importlib import resources
from typing import Any

import numpy as np

from planners import hand

__all__ = ["ViewTokens", "page_data", "render_page", "MAX_VIEW_POINTS"]

#: Points drawn per page: enough to read a scene's shape (the observed scene is a 3 mm voxel copy,
#: typically 10-40k points), small enough that the page stays ~1 MB and orbits smoothly.
MAX_VIEW_POINTS = 60_000


class ViewTokens:
    """Short-lived, session-scoped, read-only tokens for the viewer page."""

    def __init__(self, ttl_s: float, secret: bytes | None = None, clock=time.time) -> None:
        self.ttl_s = float(ttl_s)
        self._secret = secret or secrets.token_bytes(32)
        self._clock = clock

    def _mac(self, session_id: str, expiry: int) -> str:
        mac = hmac.new(self._secret, f"view:{session_id}:{expiry}".encode(), hashlib.sha256).digest()
        return base64.urlsafe_b64encode(mac).rstrip(b"=").decode()

    def issue(self, session_id: str) -> tuple[str, float]:
        expiry = int(self._clock() + self.ttl_s)
        return f"{expiry}.{self._mac(session_id, expiry)}", float(expiry - self._clock())

    def valid(self, session_id: str, token: str | None) -> bool:
        if not token or "." not in token:
            return False
        exp_s, mac = token.split(".", 1)
        if not exp_s.isdigit() or int(exp_s) < self._clock():
            return False
        return hmac.compare_digest(mac.encode(), self._mac(session_id, int(exp_s)).encode())


def _gripper_segments() -> list[list[list[float]]]:
    """The open hand as line segments in the grasp frame (planners.hand: fingertips at the TCP,
    fingers FINGER_LENGTH long, the palm bar behind them, a stem back to the hand link)."""
    h, L, T = hand.MAX_OPENING / 2, hand.FINGER_LENGTH, hand.TCP_OFFSET
    segs = [((-h, 0, 0), (-h, 0, -L)), ((h, 0, 0), (h, 0, -L)), ((-h, 0, -L), (h, 0, -L)), ((0, 0, -L), (0, 0, -T))]
    return [[list(map(float, a)), list(map(float, b))] for a, b in segs]


def page_data(session: Any, crop_radius: float, max_points: int = MAX_VIEW_POINTS) -> dict[str, Any]:
    """What the page draws, as plain lists (millimetre-rounded coordinates keep it small)."""
    scene = session.scene
    pts = np.zeros((0, 3), np.float32) if scene is None else np.asarray(scene.points, np.float32)
    lab = np.zeros(0, np.int64) if scene is None else np.asarray(scene.labels, np.int64)
    total = len(pts)
    if total > max_points:
        # a fixed stride, not a random draw: the same session always gives the same page
        keep = np.linspace(0, total - 1, max_points).astype(np.int64)
        pts, lab = pts[keep], lab[keep]
    plan = session.last_plan
    grasps = []
    if plan is not None:
        for i in range(len(plan.scores)):
            grasps.append({"matrix": np.round(plan.matrices[i].astype(np.float64), 5).tolist(),
                           "score": round(float(plan.scores[i]), 5), "crop": int(plan.crops[i])})
    return {
        "session_id": session.id,
        "points": np.round(pts.astype(np.float64), 4).ravel().tolist(),
        "labels": lab.tolist(),
        "points_total": int(total),
        "crops": [{"center": [round(float(v), 4) for v in c], "radius": float(crop_radius),
                   "instance": int(session.instances[k]) if session.instances is not None else -1}
                  for k, c in enumerate(np.asarray(session.centers))],
        "grasps": grasps,
        "plan": None if plan is None else {"method": plan.method, "target_crop": plan.target_crop},
        "gripper": _gripper_segments(),
        "plane": None if scene is None or scene.plane is None else [float(v) for v in scene.plane],
    }


def render_page(data: dict[str, Any], nonce: str) -> str:
    template = resources.files("service").joinpath("viewer.html").read_text(encoding="utf-8")
    # "</" inside a <script> would end it early: JSON allows the escaped form
    blob = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    return template.replace("__NONCE__", nonce).replace("__DATA__", blob)
