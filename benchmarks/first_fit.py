"""What a new process pays before and during its first fit: imports, the first fit, a second fit.

Each run is a fresh Python process (``--runs`` of them, one after the other) that times
``import sft``, then ``sft.fit`` on a bundled example twice (the default method), and the import of
``torch._dynamo`` that the first use of ``torch.optim`` makes (torch's optimisers are wrapped by its
compiler's ``disable``, which imports the compiler once per process). The second fit is what a
process that keeps running (a robot's loop, ``sft fit`` on a folder of observations, ``sft track``)
pays per observation. One torch thread unless ``--threads``. Writes per-run rows and the medians.

    python benchmarks/first_fit.py --runs 3 --json benchmarks/results/first_fit.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np

_RUN = """
import json, sys, time
t0 = time.perf_counter()
import torch
torch.set_num_threads(int(sys.argv[2]))
import sft
t1 = time.perf_counter()
obs = sft.Observation.load(sft.example_path(sys.argv[1]))
template = sft.Template.grid()  # the bundled examples' cloth
compiler_loaded_before = "torch._dynamo" in sys.modules
t2 = time.perf_counter()
first = sft.fit(obs, template)
t3 = time.perf_counter()
second = sft.fit(obs, template)
t4 = time.perf_counter()
print(json.dumps({"import_sft": t1 - t0, "first_fit": t3 - t2, "second_fit": t4 - t3,
                  "compiler_loaded_before_fit": compiler_loaded_before, "compiler_loaded_after": "torch._dynamo" in sys.modules,
                  "same_result": bool(torch.equal(first.vertices, second.vertices))}))
"""

_COMPILER = """
import time
import torch
t0 = time.perf_counter()
import torch._dynamo
print(time.perf_counter() - t0)
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--example", default="towel")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args()

    from sft.io import atomic_write_json
    from sft.versions import library_versions

    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
    rows = []
    for _ in range(args.runs):
        out = subprocess.run([sys.executable, "-c", _RUN, args.example, str(args.threads)], env=env, check=True,
                             capture_output=True, text=True).stdout
        row = json.loads(out.strip().splitlines()[-1])
        compiler = subprocess.run([sys.executable, "-c", _COMPILER], env=env, check=True, capture_output=True,
                                  text=True).stdout
        row["import_torch_compiler"] = float(compiler.strip().splitlines()[-1])
        rows.append(row)
        print(row)
    keys = ("import_sft", "first_fit", "second_fit", "import_torch_compiler")
    report = {"what": __doc__.split("\n\n")[0], "example": args.example, "threads": args.threads, "runs": rows,
              "median": {k: float(np.median([r[k] for r in rows])) for k in keys},
              "machine": {"cpus": os.cpu_count(), "platform": platform.platform()}, "versions": library_versions(),
              "command": f"python benchmarks/first_fit.py --example {args.example} --runs {args.runs} "
                         f"--threads {args.threads} --json {args.json}"}
    atomic_write_json(args.json, report)
    m = report["median"]
    print(f"import sft {m['import_sft']:.2f} s, first fit {m['first_fit']:.2f} s, second {m['second_fit']:.2f} s; "
          f"importing torch._dynamo alone {m['import_torch_compiler']:.2f} s")


if __name__ == "__main__":
    main()
