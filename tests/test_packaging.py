"""The wheel: built with ``python -m build``, installed into a fresh venv outside the repository.

The fresh venv gets the wheel with ``--no-deps`` and reaches the already-installed dependencies
through a plain path in a ``.pth`` file (no network, no second 2 GB install).  A plain path line
does not run the project venv's own ``.pth`` files, so the editable install of this checkout
stays invisible there: what runs is the wheel's copy, with its package data.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _copy_sources(dst: Path) -> None:
    """The tracked sources only (so the build sees neither .venv nor another build's leftovers)."""
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, check=True, capture_output=True).stdout
    for rel in filter(None, files.decode().split("\0")):
        src = ROOT / rel
        if src.is_file():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / rel)


def test_license_is_an_spdx_expression():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert isinstance(meta["project"]["license"], str)
    assert any(r.startswith("setuptools>=77") for r in meta["build-system"]["requires"])


@pytest.mark.slow
def test_wheel_installs_and_runs_outside_the_repo(tmp_path):
    pytest.importorskip("build")
    src, dist, venv, work = (tmp_path / n for n in ("src", "dist", "venv", "work"))
    _copy_sources(src)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    b = subprocess.run([sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(dist),
                        str(src)], capture_output=True, text=True, env=env, timeout=300)
    assert b.returncode == 0, b.stdout[-3000:] + b.stderr[-3000:]
    log = (b.stdout + b.stderr).lower()
    assert "deprecat" not in log, [ln for ln in log.splitlines() if "deprecat" in ln]
    (wheel,) = dist.glob("sl_scanner-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {"scanner/py.typed", "scanner/selftest/limits-v1.toml", "hil_sim/py.typed"} <= names

    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    vpy = venv / "bin" / "python"
    site = Path(subprocess.run([str(vpy), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    (site / "_project_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    inst = subprocess.run([sys.executable, "-m", "pip", "--python", str(vpy), "install", "-q", "--no-deps",
                           "--no-index", str(wheel)], capture_output=True, text=True, env=env, timeout=300)
    assert inst.returncode == 0, inst.stderr[-3000:]

    work.mkdir()
    scanner = str(venv / "bin" / "scanner")

    def run(*args: str) -> str:
        r = subprocess.run([scanner, *args], cwd=work, capture_output=True, text=True, env=env, timeout=600)
        assert r.returncode == 0, f"scanner {' '.join(args)}: {r.stdout[-2000:]} {r.stderr[-2000:]}"
        return r.stdout

    code = "import scanner, hil_sim; print(scanner.__file__, hil_sim.__file__)"
    where = subprocess.run([str(vpy), "-c", code], cwd=work, check=True, capture_output=True, text=True,
                           env=env).stdout
    assert str(site) in where and str(ROOT) not in where, where
    run("patterns", "--out", "pat")
    assert (work / "pat" / "sequence.json").is_file()
    run("sim", "capture", "--scene", "plane", "--distance", "400", "--out", "cap", "--quiet")
    doc = json.loads(run("reconstruct", "cap", "--out", "cloud.ply", "--json").strip().splitlines()[-1])
    assert doc["points"] > 10000 and (work / "cloud.ply").stat().st_size > 10000 * 12
    code = "from scanner.selftest.limits import load_limits; print(load_limits())"
    lim = subprocess.run([str(vpy), "-c", code], cwd=work, capture_output=True, text=True, env=env)
    assert lim.returncode == 0, lim.stderr[-2000:]
