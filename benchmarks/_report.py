"""What the benchmarks that resume from their JSON share: opening the report and its rows."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path


def open_report(path: Path, command: str, **fields) -> tuple[dict, list[dict], set[int]]:
    """The JSON report at ``path`` (empty when there is none yet), updated with ``command``, this
    machine (one process), the library versions, the git revision and ``fields``; its ``rows``
    and the sample indices they hold (done: not run again)."""
    from sft.eval.bench import _git_revision
    from sft.versions import library_versions

    report = json.loads(path.read_text()) if path.is_file() else {}
    rows = report.get("rows", [])
    report.update(command=command, machine={"cpus": os.cpu_count(), "platform": platform.platform(), "processes": 1},
                  versions=library_versions(), git_revision=_git_revision(), **fields)
    return report, rows, {r["index"] for r in rows}
