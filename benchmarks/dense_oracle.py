"""What exact dense correspondences would give: ``arap-icp`` fed the truth's own correspondences.

For each sample, ``--count`` pixels of the observed cloth are tied to the template point the true
mesh shows there (exact ray casting), optionally moved on the template by Gaussian noise of
``--noise`` shorter sides (what a learned network's errors might be). ``arap-icp`` is then run with
its default landmark gate (0.1 of the shorter side: a landmark further than that from the current
estimate is dropped) and with the gate open and a stronger weight (``hybrid``'s ``dense_arap``),
and the visible and hidden vertex errors are reported. The default ``hybrid`` estimate's error is
given for reference when ``--reference`` names an ``any_cloth.py`` JSON.

Example (one thread)::

    OMP_NUM_THREADS=1 python benchmarks/dense_oracle.py --protocol crumple --samples 1,3,7,19 \\
        --reference benchmarks/results/any_cloth_crumple200.json --json benchmarks/results/dense_oracle_crumple.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import torch

from sft.classical.arap import estimate_arap_icp
from sft.classical.matching import _depth_points, uv_to_surface
from sft.classical.settings import ArapSettings
from sft.data import load_split
from sft.eval.protocols import get_protocol, protocol_data
from sft.geometry.correspondences import Matches
from sft.io import atomic_write_json
from sft.pipeline.hybrid import HybridSettings
from sft.render.raycast import raycast
from sft.versions import library_versions


def exact_matches(obs, template, truth, count: int, noise: float, rng: np.random.Generator) -> Matches:
    """``count`` pixels of the observed mask tied to the truth's surface point there (moved by ``noise``)."""
    r = raycast(truth, template.faces, obs.camera, shade=False)
    hit = r.mask[0, 0].numpy() & obs.mask[0].numpy()
    ys, xs = np.nonzero(hit)
    pick = rng.choice(len(xs), size=min(count, len(xs)), replace=False)
    xs, ys = xs[pick], ys[pick]
    faces = r.face_ids[0, 0].numpy()[ys, xs]
    bary = r.bary[0].numpy()[:, ys, xs].T.astype(np.float64)
    if noise > 0:  # move each point on the flat template, then find its face again through the UVs
        tri = template.faces.numpy()
        rest = template.verts.double().numpy()[:, :2]
        to_uv = np.linalg.lstsq(np.c_[rest, np.ones(len(rest))], template.uvs.double().numpy(), rcond=None)[0]
        p = np.einsum("mk,mkd->md", bary, rest[tri[faces]]) + rng.normal(0.0, noise * template.shorter_side, (len(xs), 2))
        p = np.clip(p, rest.min(0) + 1e-6, rest.max(0) - 1e-6)
        faces, bary = uv_to_surface(template, np.c_[p, np.ones(len(p))] @ to_uv)
        ok = faces >= 0
        xs, ys, faces, bary = xs[ok], ys[ok], faces[ok], bary[ok]
    pixels = np.c_[xs, ys].astype(np.float64)
    return Matches(pixels, faces.astype(np.int64), bary, _depth_points(obs, pixels), np.zeros(len(pixels), bool),
                   {"exact": len(pixels)})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--protocol", default="crumple")
    parser.add_argument("--samples", default="0,1,2,3", help="comma-separated sample indices")
    parser.add_argument("--count", type=int, default=300)
    parser.add_argument("--noise", default="0,0.1", help="comma-separated noise levels (shorter sides)")
    parser.add_argument("--data", default=None, help="benchmark data root (default: $SFT_DATA or ~/.cache/sft)")
    parser.add_argument("--reference", default=None, help="an any_cloth.py JSON with the default method's per-sample errors")
    parser.add_argument("--json", required=True)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    protocol = get_protocol(args.protocol)
    indices = [int(x) for x in args.samples.split(",")]
    split = load_split(protocol_data(protocol, args.data, limit=max(indices) + 1, workers=1, progress=False), allow_incomplete=True)
    reference = None
    if args.reference:
        ref = json.load(open(args.reference))["protocols"][args.protocol]["methods"]["hybrid"]["per_sample"]
        reference = {i: ref[i] for i in indices if i < len(ref)}
    variants = {"default gate": ArapSettings(), "gate open": HybridSettings().dense_arap}
    records = []
    for noise in [float(x) for x in args.noise.split(",")]:
        rng = np.random.default_rng(0)
        for i in indices:
            obs, template, truth = split.observation(i), split.template_at(i), split.verts(i)
            found = exact_matches(obs, template, truth, args.count, noise, rng)
            seen = raycast(truth, template.faces, obs.camera, shade=False).face_ids[0, 0].numpy()
            visible = np.zeros(template.num_verts, bool)
            visible[template.faces.numpy()[np.unique(seen[seen >= 0])].ravel()] = True
            rec = {"index": i, "noise": noise, "matches": len(found), "visible_share": float(visible.mean())}
            for name, settings in variants.items():
                err = (estimate_arap_icp(obs, template, settings, matches=found).vertices - truth).norm(dim=-1).numpy()
                rec[name] = {"mean": float(err.mean()), "visible": float(err[visible].mean()), "hidden": float(err[~visible].mean())}
            if reference is not None:
                rec["hybrid_default"] = reference.get(i)
            records.append(rec)
            print(json.dumps(rec), flush=True)
    summary = {}
    for noise in sorted({r["noise"] for r in records}):
        rows = [r for r in records if r["noise"] == noise]
        summary[str(noise)] = {name: float(np.mean([r[name]["mean"] for r in rows])) for name in variants}
        if reference is not None:
            summary[str(noise)]["hybrid_default"] = float(np.mean([r["hybrid_default"] for r in rows]))
    atomic_write_json(args.json, {"command": "python " + " ".join(sys.argv), "protocol": args.protocol, "count": args.count,
                                  "threads": {"torch": 1, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS")},
                                  "versions": library_versions(), "summary": summary, "records": records})
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
