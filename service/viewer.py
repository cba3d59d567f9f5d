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

__all__ = ["ViewTokens", "view_frame", "page_data", "episode_page_data", "render_page", "MAX_VIEW_POINTS"]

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


def view_frame(points, labels, centers, crop_radius: float, *, instances=None, matrices=(), scores=(),
               crops=(), plan: dict[str, Any] | None = None, plane=None,
               max_points: int = MAX_VIEW_POINTS) -> dict[str, Any]:
    """One observation as the page draws it, from plain arrays (no session, no server): the cloud
    (N, 3) with its instance labels (N,) (-1: background), crop centres (K, 3) of radius
    ``crop_radius`` (``instances`` (K,): the label each is centred on, -1 unknown), and the plan's
    grasps best first (``matrices`` (G, 4, 4) T_world_grasp, ``scores`` (G,), ``crops`` (G,)).
    Millimetre-rounded plain lists keep the page small. The live view (``page_data``) and
    ``equigq replay view`` (``clients/replay/view.py``) both build their pages from this."""
    pts = np.asarray(points, np.float32).reshape(-1, 3)
    lab = np.full(len(pts), -1, np.int64) if labels is None else np.asarray(labels, np.int64).reshape(-1)
    if lab.shape != (len(pts),):
        raise ValueError(f"labels: expected shape ({len(pts)},), got {lab.shape}")
    total = len(pts)
    if total > max_points:
        # a fixed stride, not a random draw: the same observation always gives the same page
        keep = np.linspace(0, total - 1, max_points).astype(np.int64)
        pts, lab = pts[keep], lab[keep]
    cen = np.asarray(centers, np.float64).reshape(-1, 3)
    inst = None if instances is None else np.asarray(instances).reshape(-1)
    mats = np.asarray(matrices, np.float64).reshape(-1, 4, 4)
    grasps = [{"matrix": np.round(mats[i], 5).tolist(), "score": round(float(scores[i]), 5), "crop": int(crops[i])}
              for i in range(len(mats))]
    return {
        "points": np.round(pts.astype(np.float64), 4).ravel().tolist(),
        "labels": lab.tolist(),
        "points_total": int(total),
        "crops": [{"center": [round(float(v), 4) for v in c], "radius": float(crop_radius),
                   "instance": int(inst[k]) if inst is not None else -1} for k, c in enumerate(cen)],
        "grasps": grasps,
        "plan": plan,
        "plane": None if plane is None else [float(v) for v in plane],
    }


def page_data(session: Any, crop_radius: float, max_points: int = MAX_VIEW_POINTS) -> dict[str, Any]:
    """The live page's data: the session's observed (voxel) cloud, its crops, its last plan."""
    scene = session.scene
    plan = session.last_plan
    frame = view_frame(
        np.zeros((0, 3), np.float32) if scene is None else scene.points,
        np.zeros(0, np.int64) if scene is None else scene.labels,
        session.centers, crop_radius, instances=session.instances,
        matrices=() if plan is None else plan.matrices, scores=() if plan is None else plan.scores,
        crops=() if plan is None else plan.crops,
        plan=None if plan is None else {"method": plan.method, "target_crop": plan.target_crop},
        plane=None if scene is None else scene.plane, max_points=max_points)
    return {"session_id": session.id, **frame, "gripper": _gripper_segments()}


def episode_page_data(frames: list[dict[str, Any]], episode: dict[str, Any],
                      start: int = 0) -> dict[str, Any]:
    """A page of several observations (``view_frame`` dicts, e.g. the attempts of a replayed
    episode), stepped through with the arrow keys or the page's buttons; ``frames[k]["meta"]``
    (optional) is a dict of short facts shown for frame k (outcome, ...), ``episode`` those shown
    for all. ``start``: the frame shown first (the page's ``?attempt=K`` overrides it)."""
    if not frames:
        raise ValueError("frames: expected at least one observation")
    if not 0 <= start < len(frames):
        raise ValueError(f"start: expected 0..{len(frames) - 1}, got {start}")
    return {"session_id": None, "frames": frames, "start": int(start), "episode": dict(episode),
            "gripper": _gripper_segments()}


def render_page(data: dict[str, Any], nonce: str) -> str:
    template = resources.files("service").joinpath("viewer.html").read_text(encoding="utf-8")
    # "</" inside a <script> would end it early: JSON allows the escaped form
    blob = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    return template.replace("__NONCE__", nonce).replace("__DATA__", blob)
