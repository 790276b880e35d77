"""Behaviour check: do two versions of the code give the same `sft bench` results, to the bit?

A refactoring that must not change behaviour (issue 17) is checked this way: run the same
`sft bench` jobs with each version of the code on the same data, digest each run (every
estimate's float32 bytes hashed, every metric kept), and compare the digests.

    # each version of the code, on the same data (SFT_DATA); --code picks the checkout to import
    python benchmarks/behaviour_check.py run --code /tmp/sft-before --out /tmp/behaviour-before
    python benchmarks/behaviour_check.py run --code . --out /tmp/behaviour-after
    python benchmarks/behaviour_check.py compare /tmp/behaviour-before/digest.json \\
        /tmp/behaviour-after/digest.json --json benchmarks/results/behaviour_check.json

The jobs: every method on the first ``--limit-others`` samples of `paper` and `folds`, and
`hybrid` (the default method) on the first ``--limit`` of each. Torch runs one thread per worker,
so the fits are deterministic and the digests must match exactly.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

METHODS = ("template", "rigid-icp", "deformnet", "arap-icp", "convex-sft", "optimize", "hybrid")
METRICS = ("mean_vertex_error", "visible_vertex_error", "occluded_vertex_error", "chamfer", "mask_iou")


def _jobs(limit: int, limit_others: int) -> list[tuple[str, str, int]]:
    others = ",".join(m for m in METHODS if m != "hybrid")
    jobs = []
    for protocol in ("paper", "folds"):
        jobs.append((protocol, "hybrid", limit))
        if limit_others > 0:
            jobs.append((protocol, others, limit_others))
    return jobs


def _shim(code: Path) -> Path:
    """A folder that imports ``sft`` and ``sft_cli`` from the checkout ``code``."""
    shim = Path(tempfile.mkdtemp(prefix="sft-shim-"))
    (shim / "sft").symlink_to(code.resolve() / "sft")
    (shim / "sft_cli").symlink_to(code.resolve() / "cli")
    return shim


def _git(code: Path) -> str | None:
    try:
        return subprocess.run(["git", "-C", str(code), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def digest_run(bench_dir: Path) -> dict:
    """``{method: {index: {sha256, metrics..., success}}}`` of one `sft bench` output folder."""
    out: dict[str, dict[str, dict]] = {}
    for line in (bench_dir / "samples.jsonl").read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        entry = {"success": bool(record.get("success")), **{m: record.get(m) for m in METRICS}}
        path = bench_dir / "estimates" / record["method"] / f"{record['index']:05d}.npy"
        if path.is_file():
            entry["sha256"] = hashlib.sha256(np.ascontiguousarray(np.load(path), dtype=np.float32).tobytes()).hexdigest()
        else:
            entry["error"] = record.get("error")
        out.setdefault(record["method"], {})[str(record["index"])] = entry
    return out


def run(args: argparse.Namespace) -> None:
    code, out = Path(args.code), Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    shim = _shim(code)
    env = dict(os.environ, PYTHONPATH=str(shim), OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE", MPLBACKEND="Agg")
    digest = {"code": str(code.resolve()), "git_revision": _git(code), "runs": {}}
    for protocol, methods, limit in _jobs(args.limit, args.limit_others):
        name = f"{protocol}-{'hybrid' if methods == 'hybrid' else 'others'}"
        cmd = [sys.executable, "-c", "import sft; print('sft from', sft.__file__); from sft_cli.main import cli; cli()", "bench", "--protocol", protocol,
               "--methods", methods, "--limit", str(limit), "--workers", str(args.workers), "--no-hausdorff",
               "--out", str(out / name)]
        print("+", " ".join(cmd[3:]), flush=True)
        start = time.perf_counter()
        # Run from the shim folder: the current directory comes first on sys.path.
        subprocess.run(cmd, env=env, cwd=shim, check=True)
        digest["runs"][name] = {"command": "sft " + " ".join(cmd[3:]), "seconds": time.perf_counter() - start,
                                "results": digest_run(out / name)}
    (out / "digest.json").write_text(json.dumps(digest, indent=1))
    print(f"wrote {out / 'digest.json'}")


def _same(a: dict, b: dict | None) -> bool:
    """The same estimate to the bit, or the same failure (same message)."""
    if b is None:
        return False
    if a.get("sha256") or b.get("sha256"):
        return a.get("sha256") == b.get("sha256")
    return a.get("success") == b.get("success") and a.get("error") == b.get("error")


def compare(args: argparse.Namespace) -> None:
    a, b = (json.loads(Path(p).read_text()) for p in (args.before, args.after))
    report = {"before": {"code": a["code"], "git_revision": a["git_revision"]},
              "after": {"code": b["code"], "git_revision": b["git_revision"]}, "runs": {}}
    same_all = True
    for name, run_a in a["runs"].items():
        run_b = b["runs"].get(name, {"results": {}})
        per_method = {}
        for method, samples in run_a["results"].items():
            other = run_b["results"].get(method, {})
            if args.common_only:  # compare the samples both runs hold (a shorter check run)
                samples = {i: s for i, s in samples.items() if i in other}
            identical = sum(_same(s, other.get(i)) for i, s in samples.items())
            errors_a = [s.get("mean_vertex_error") for s in samples.values()]
            errors_b = [other.get(i, {}).get("mean_vertex_error") for i in samples]
            ok = [(x, y) for x, y in zip(errors_a, errors_b) if x is not None and y is not None]
            per_method[method] = {
                "samples": len(samples), "identical": int(identical),
                "mean_error_before": float(np.mean([x for x, _ in ok])) if ok else None,
                "mean_error_after": float(np.mean([y for _, y in ok])) if ok else None,
                "max_abs_error_difference": float(max(abs(x - y) for x, y in ok)) if ok else None,
            }
            same_all &= identical == len(samples) and all(i in other for i in samples)
        report["runs"][name] = {"command": run_a["command"], "methods": per_method}
    report["identical"] = bool(same_all)
    text = json.dumps(report, indent=1)
    if args.json:
        Path(args.json).write_text(text + "\n")
    print(text)
    sys.exit(0 if same_all else 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("run", help="run the bench jobs with one checkout and digest them")
    p.add_argument("--code", default=".", help="the checkout whose sft and cli are imported")
    p.add_argument("--out", required=True)
    p.add_argument("--limit", type=int, default=50, help="hybrid's samples per protocol")
    p.add_argument("--limit-others", type=int, default=20, help="the other methods' samples per protocol")
    p.add_argument("--workers", type=int, default=2)
    p.set_defaults(fn=run)
    c = sub.add_parser("compare", help="compare two digests; exit 1 unless identical")
    c.add_argument("before")
    c.add_argument("after")
    c.add_argument("--json", help="write the comparison here")
    c.add_argument("--common-only", action="store_true", help="compare only the samples both digests hold")
    c.set_defaults(fn=compare)
    args = parser.parse_args()
    args.fn(args)


if __name__ == "__main__":
    main()
