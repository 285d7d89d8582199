"""The CLI imports only the command it runs: ``scanner --help`` lists every command from a static
table without importing numpy, OpenCV, open3d, ZeroMQ or SQLAlchemy."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from scanner.cli import COMMAND_HELP, COMMAND_MODULES, build_parser

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numpy", "cv2", "open3d", "zmq", "sqlalchemy", "matplotlib", "depthai", "numba")


def _modules_after(argv: list[str]) -> set[str]:
    code = "\n".join(["import json, sys", "from scanner.cli import main", "try:", f"    main({argv!r})",
                      "except SystemExit:", "    pass",
                      "print(json.dumps(sorted(sys.modules)), file=sys.stderr)"])
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    return set(json.loads(r.stderr.strip().splitlines()[-1]))


def test_static_help_table_matches_the_modules():
    parser = build_parser()  # imports every command module
    sub = next(a for a in parser._actions if a.dest == "command")
    helps = {a.dest: a.help for a in sub._choices_actions}
    assert set(COMMAND_HELP) == set(COMMAND_MODULES) == set(helps)
    assert {n: COMMAND_HELP[n] for n in helps} == helps


def test_help_imports_no_heavy_module():
    mods = _modules_after(["--help"])
    assert not [m for m in HEAVY if m in mods]
    assert not [m for m in mods if m.startswith("scanner.commands.")]


@pytest.mark.parametrize("argv, absent", [
    (["patterns", "--help"], ("open3d", "sqlalchemy", "zmq", "depthai", "matplotlib")),
    (["selftest", "history", "--help"], ("open3d", "cv2", "zmq", "depthai", "matplotlib")),
])
def test_a_command_imports_its_own_module_only(argv, absent):
    mods = _modules_after(argv)
    assert f"scanner.commands.{argv[0]}" in mods
    others = [m for m in mods if m.startswith("scanner.commands.") and m != f"scanner.commands.{argv[0]}"]
    assert others == []
    assert not [m for m in absent if m in mods]
