"""How many of a dataset's scenes are not at rest (clients/replay/RESULTS.md U): every n-th shard's
scenes rebuilt from their specs and stepped for the cell's 0.25 s approach; scenes whose objects
move > 1 mm, and the grasps labelled in them.

    python -m bench.data_drift data/v2/train 60
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


def main(folder: str, n_shards: int) -> dict:
    from sim.dataset import _read_shard
    from sim.scene import SceneSpec, scene_drift

    root = Path(folder)
    shards = json.loads((root / "manifest.json").read_text())["shards"]
    names = sorted(shards)[:: max(1, len(shards) // n_shards)][:n_shards]
    tot: dict[str, list[int]] = {}
    for name in names:
        d = _read_shard(root / shards[name]["file"], shards[name])
        for j, sj in enumerate(d["specs"]):
            spec = SceneSpec.from_json(str(sj))
            moving = float(scene_drift(spec).max(initial=0.0)) > 1e-3
            a = tot.setdefault(f"{spec.object_set}/{'moving' if moving else 'still'}", [0, 0])
            a[0] += 1
            a[1] += int((d["scene"] == d["meta"]["first_scene"] + j).sum())
    return {"folder": folder, "shards": len(names), "scenes_and_grasps": tot}


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 60), indent=1))
