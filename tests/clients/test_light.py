"""The SDK must work on a robot-cell PC without torch, and speak the server's error names."""
from __future__ import annotations

import inspect
import subprocess
import sys
import textwrap

import clients.errors as sdk_errors
import service.errors as server_errors
from tests.service.helpers import ROOT


def test_sdk_imports_and_runs_without_torch():
    code = textwrap.dedent("""
        import sys
        class Block:
            def find_spec(self, name, path=None, target=None):
                if name == "torch" or name.startswith("torch.") or name in ("fastapi", "open3d", "pybullet"):
                    raise ImportError(f"blocked: {name}")
        sys.meta_path.insert(0, Block())
        import httpx, numpy as np
        from clients import GraspClient, wire
        from model.pose import Pose  # numpy-only pose helpers stay usable
        def handler(request):
            body = wire.unpack(request.read())
            assert body["points"].dtype == np.float32 and body["points"].shape == (4, 3)
            out = {"session_id": "s1", "crops": [{"index": 0, "center": [0, 0, 0], "n_points": 4}],
                   "crop_source": "explicit", "expires_in_s": 60.0, "weights_id": "w", "timings": {}}
            return httpx.Response(200, content=wire.pack(out), headers={"content-type": wire.MSGPACK})
        with GraspClient("http://x", transport=httpx.MockTransport(handler)) as c:
            s = c.encode(np.zeros((4, 3)))
        assert s.session_id == "s1" and s.n_crops == 1
        assert not any(m == "torch" or m.startswith("torch.") for m in sys.modules)
        print("ok")
    """)
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def _codes(module) -> dict[str, str]:
    base = module.EquiGQError
    return {name: cls.code for name, cls in inspect.getmembers(module, inspect.isclass)
            if issubclass(cls, base) and cls.__module__ == module.__name__}


def test_sdk_raises_the_server_error_names():
    server, sdk = _codes(server_errors), _codes(sdk_errors)
    for name, code in server.items():
        assert sdk.get(name) == code, f"SDK lacks {name} ({code})"
        assert sdk_errors.error_for(code).__name__ == name or code == "internal_error"
    # same parent-child relations (NoCrops is an InvalidInput on both sides, ...)
    for name in server:
        s_bases = [b.__name__ for b in getattr(server_errors, name).__mro__ if b.__name__ in server]
        c_bases = [b.__name__ for b in getattr(sdk_errors, name).__mro__ if b.__name__ in server]
        assert s_bases == c_bases, name
