"""Time the exact renderer (`sft.render.render_template`) and the ray caster's hits
(`sft.render.raycast.raycast_hits`) against a baseline revision of the code.

The tracker ray casts every refined frame many times (its predictions' silhouettes, each
Gauss-Newton step, the score), and `hybrid` renders for its flow and score. This times those
casts on frames of a protocol: renders shaded (the flow's) and unshaded (the geometry alone), and
the hits alone, with the working tree and with ``--baseline`` (checked out into a temporary git
worktree). The two sides run as alternating processes of one torch thread, so both see the
machine's load of the moment; each side's figure is its fastest round. The outputs of both sides
are also compared for equality.

    python benchmarks/exact_render_speed.py --baseline HEAD~1 --protocol track-folds --frames 6 \\
        --json benchmarks/results/exact_render_speed.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

_RUN = r"""
import hashlib, json, os, sys, time
import torch
torch.set_num_threads(1)
import sft
from sft.data import load_split
from sft.render import render_template
from sft.render.raycast import raycast_hits
assert sft.__file__.startswith(sys.argv[1]), (sft.__file__, sys.argv[1])
split = load_split(sys.argv[2], allow_incomplete=True)
frames, rounds = int(sys.argv[3]), int(sys.argv[4])
cases = []
for k in range(frames):
    if split.is_sequence:
        i, f = k // 3, 10 + 10 * (k % 3)
        cases.append((split.frame_observation(i, f), split.template_at(i), split.frame_verts(i, f)))
    else:
        cases.append((split.observation(k), split.template_at(k), torch.as_tensor(split[k]["verts"]).float()))
digest = hashlib.sha256()
for o, t, v in cases:
    for shade in (True, False):
        r = render_template(t, o.camera, v, shade=shade)
        for x in (r.rgb, r.depth, r.normals, r.mask, r.face_ids, r.bary):
            digest.update(x.numpy().tobytes())
    h = raycast_hits(v, t.faces, o.camera)
    for x in (h.face_ids, h.bary, h.depth):
        digest.update(x.tobytes())
out = {"digest": digest.hexdigest()}
kinds = {"shaded": lambda o, t, v: render_template(t, o.camera, v, shade=True),
         "unshaded": lambda o, t, v: render_template(t, o.camera, v, shade=False),
         "hits": lambda o, t, v: raycast_hits(v, t.faces, o.camera)}
for name, cast in kinds.items():
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(10):
            for o, t, v in cases:
                cast(o, t, v)
        best = min(best, (time.perf_counter() - start) / (10 * len(cases)))
    out[name] = 1000.0 * best
print(json.dumps(out))
"""


def _side(root: Path, folder: str, frames: int, rounds: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1")
    done = subprocess.run([sys.executable, "-c", _RUN, str(root), folder, str(frames), str(rounds)], env=env, cwd=root,
                          check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    from sft.io import atomic_write_json

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--baseline", required=True, help="git revision to compare with")
    p.add_argument("--protocol", default="track-folds")
    p.add_argument("--data", default="/tmp/sft-data")
    p.add_argument("--frames", type=int, default=6)
    p.add_argument("--rounds", type=int, default=5, help="timed rounds of 10 renders of every frame, per process")
    p.add_argument("--alternations", type=int, default=3, help="processes per side, alternating")
    p.add_argument("--json", required=True)
    a = p.parse_args()
    here = Path(__file__).resolve().parents[1]
    folder = str(Path(a.data) / f"bench-{a.protocol}" / "test")
    revision = subprocess.run(["git", "rev-parse", "--short", a.baseline], cwd=here, check=True, capture_output=True,
                              text=True).stdout.strip()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "baseline"
        subprocess.run(["git", "worktree", "add", "--detach", str(base), revision], cwd=here, check=True,
                       capture_output=True)
        try:
            runs = {"baseline": [], "working tree": []}
            for _ in range(a.alternations):
                runs["baseline"].append(_side(base, folder, a.frames, a.rounds))
                runs["working tree"].append(_side(here, folder, a.frames, a.rounds))
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(base)], cwd=here, check=False)
    kinds = ("shaded", "unshaded", "hits")
    best = {side: {k: min(r[k] for r in rs) for k in kinds} for side, rs in runs.items()}
    out = {
        "what": "ms per exact render (render_template, shaded and unshaded) and per ray cast of the hits alone "
                "(raycast_hits) at the protocol's image size, fastest round of each side",
        "protocol": a.protocol, "frames": a.frames, "baseline": revision, "threads": 1,
        "machine": platform.processor() or platform.machine(), "ms": best,
        "ratio": {k: best["working tree"][k] / best["baseline"][k] for k in kinds},
        "same_renders": len({r["digest"] for rs in runs.values() for r in rs}) == 1,
        "runs": runs, "command": "python benchmarks/exact_render_speed.py " + " ".join(sys.argv[1:]),
    }
    atomic_write_json(a.json, out)
    print(json.dumps({k: out[k] for k in ("ms", "ratio", "same_renders")}, indent=1))


if __name__ == "__main__":
    main()
