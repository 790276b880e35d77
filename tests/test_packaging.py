"""The package list in setup.cfg must name every subpackage, or a wheel install silently lacks it."""

from __future__ import annotations

import configparser
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed():
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / "setup.cfg")
    listed = {line.strip() for line in cfg["options"]["packages"].splitlines() if line.strip()}
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "sft").rglob("__init__.py")}
    found |= {"sft_cli"} if (ROOT / "cli" / "__init__.py").is_file() else set()
    assert found <= listed, f"add to setup.cfg [options] packages: {sorted(found - listed)}"
