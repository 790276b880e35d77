"""What the benchmarks that resume from their JSON share: their options, their samples, opening the report and its rows."""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path


def sample_parser(doc: str, *, protocol: str, limit: int, threads: int) -> argparse.ArgumentParser:
    """The options such a benchmark shares: ``--protocol``, ``--data``, ``--limit``, ``--threads``
    (of its one process) and ``--json``, with these defaults."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--protocol", default=protocol)
    parser.add_argument("--data", default=None, help="where the protocol's data are kept (made if missing)")
    parser.add_argument("--limit", type=int, default=limit)
    parser.add_argument("--threads", type=int, default=threads, help="torch threads of the one process")
    parser.add_argument("--json", type=Path, required=True)
    return parser


def sample_split(args: argparse.Namespace):
    """The first ``args.limit`` samples of ``args.protocol`` (made under ``args.data`` when missing),
    as a :class:`sft.data.SplitData`."""
    from sft.data import load_split
    from sft.eval.protocols import get_protocol, protocol_data

    root = protocol_data(get_protocol(args.protocol), args.data, limit=args.limit, progress=False)
    return load_split(root, allow_incomplete=True)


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
