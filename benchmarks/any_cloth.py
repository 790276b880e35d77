"""Any cloth: the default method against the baselines on every protocol, by each protocol's headline error.

Runs ``sft bench`` (in-process, :func:`sft.eval.bench.run_bench`) for each protocol and method on
the first ``--limit`` test samples, into ``--out/PROTOCOL`` (resumable: a re-run skips finished
fits), and writes one JSON: per protocol and method the headline error (the symmetric vertex
error where the template has symmetries its texture does not break, else the mean vertex error;
both are kept), its median, the seconds per fit, and whether the default method is at least as
good as the best baseline.

    OMP_NUM_THREADS=1 python benchmarks/any_cloth.py --limit 20 --workers 2 \\
        --protocols square,crumple,crumple-plain,aspect,plain --methods hybrid,arap-icp,optimize \\
        --out /tmp/any-cloth --json benchmarks/results/any_cloth_first20.json

``--set METHOD:KEY=VALUE`` (repeatable) changes one method's setting, as ``sft bench --set`` does,
for example another network: ``--set hybrid:network.checkpoint=runs/crumple/best.pt``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--protocols", default="square,crumple,crumple-plain,aspect,plain")
    parser.add_argument("--methods", default="hybrid,arap-icp,optimize")
    parser.add_argument("--default", default="hybrid", help="the method that must not lose")
    parser.add_argument("--limit", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--data", default=None, help="where the protocols' data are kept (default $SFT_DATA)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--json", type=Path, required=True)
    parser.add_argument("--set", dest="assignments", action="append", default=[], metavar="METHOD:KEY=VALUE",
                        help="change one setting of one method (repeatable; values as JSON)")
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    from sft.eval.bench import read_records, run_bench
    from sft.eval.protocols import get_protocol, protocol_data
    from sft.errors import InputError
    from sft.io import atomic_write_json
    from sft.pipeline.registry import method_settings
    from sft.versions import library_versions

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    changes: dict[str, list[str]] = {m: [] for m in methods}
    for text in args.assignments:
        target, sep, rest = text.partition(":")
        if not sep or "=" in target or target not in changes:
            raise InputError(f"--set {text}: expected METHOD:KEY=VALUE with METHOD one of {','.join(methods)}")
        changes[target].append(rest)
    settings = {m: method_settings(m, None, changes[m]) for m in methods if changes[m]}
    report: dict = {"command": "python benchmarks/any_cloth.py " + shlex.join(sys.argv[1:]), "limit": args.limit, "methods": methods, "default": args.default, "workers": args.workers,
                    "set": args.assignments,
                    "threads": {"torch": 1, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS")},
                    "machine": platform.platform(), "cpus": os.cpu_count(), "versions": library_versions(), "protocols": {}}
    for name in [p.strip() for p in args.protocols.split(",") if p.strip()]:
        proto = get_protocol(name)
        folder = protocol_data(proto, args.data, limit=args.limit, workers=args.workers, progress=False)
        summary = run_bench(folder, methods=methods, out=args.out / name, limit=args.limit, workers=args.workers,
                            settings=settings or None, protocol=proto.to_dict(), hausdorff=False, progress=True)
        headline = summary["headline"]
        records = read_records(args.out / name / "samples.jsonl")
        rows = {}
        for m in methods:
            s = summary["methods"][m]
            metric = s["metrics"].get(headline) or {}
            raw = s["metrics"].get("mean_vertex_error") or {}
            rows[m] = {"headline_mean": metric.get("mean"), "headline_median": metric.get("median"),
                       "headline_fraction_of_shorter_side": s["metrics"].get(f"{headline}_fraction", {}).get("mean"),
                       "mean_vertex_error": raw.get("mean"), "succeeded": s["succeeded"], "samples": s["samples"],
                       "seconds_per_sample": s["seconds_per_sample"],
                       "per_sample": [r.get(headline) for r in sorted(records, key=lambda r: r["index"]) if r["method"] == m]}
        baselines = [r["headline_mean"] for m, r in rows.items() if m != args.default and r["headline_mean"] is not None
                     and r["succeeded"] == r["samples"]]
        default = rows.get(args.default, {}).get("headline_mean")
        report["protocols"][name] = {
            "headline": headline, "symmetries": summary["symmetries"], "description": proto.description,
            "methods": rows, "git_revision": summary["git_revision"],
            "default_at_least_as_good_as_best_baseline": None if default is None or not baselines else bool(default <= min(baselines)),
        }
        atomic_write_json(args.json, report)
        print(name, json.dumps({m: r["headline_mean"] for m, r in rows.items()}), flush=True)


if __name__ == "__main__":
    main()
