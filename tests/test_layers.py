"""The architecture's contracts: one-way layers (import-linter, declared in pyproject.toml), backends
found through the registry (built-in and entry point alike) and capabilities declared, not probed."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("scanner", "calibration", "daemon", "hil_sim")
LINT = Path(sys.executable).with_name("lint-imports")


def _lint(root: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([str(LINT), "--no-cache"], cwd=root, env=env, capture_output=True, text=True,
                          timeout=300)


def _copy_tree(dst: Path) -> Path:
    ignore = shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc")
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, dst / pkg, ignore=ignore)
    shutil.copy(ROOT / "pyproject.toml", dst / "pyproject.toml")
    return dst


@pytest.fixture(scope="module")
def lint_copy(tmp_path_factory):
    if not LINT.exists():
        pytest.fail("import-linter is part of the test dependencies (lint-imports not found)")
    return _copy_tree(tmp_path_factory.mktemp("layers"))


def test_layer_contracts_hold() -> None:
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(r"2 kept, 0 broken", r.stdout), r.stdout


@pytest.mark.parametrize(
    ("module", "bad_import", "contract"),
    [
        ("scanner/patterns.py", "import daemon.core", "applications > workflows"),  # core -> application
        ("scanner/stereo", "import hil_sim.render", "applications > workflows"),  # core -> simulator
        ("hil_sim/scenes.py", "import calibration.solve", "applications > workflows"),  # backend -> workflow
        ("scanner/decode.py", "import scanner.backends.usb", "applications > workflows"),  # core -> backend
    ],
)
def test_wrong_way_import_fails(lint_copy: Path, module: str, bad_import: str, contract: str) -> None:
    path = lint_copy / module
    if not path.is_file():  # a module that may be a file or a package
        path = path.with_suffix(".py") if path.with_suffix(".py").is_file() else path / "__init__.py"
    original = path.read_text()
    try:
        path.write_text(original + f"\n{bad_import}  # deliberately wrong\n")
        r = _lint(lint_copy)
    finally:
        path.write_text(original)
    assert r.returncode != 0, r.stdout
    assert "BROKEN" in r.stdout and contract in r.stdout
    assert bad_import.split()[1] in r.stdout  # the report names the offending import


def test_new_core_module_needs_a_layer(lint_copy: Path) -> None:
    new = lint_copy / "scanner" / "newthing.py"
    new.write_text('"""A module nobody placed in a layer."""\n')
    try:
        r = _lint(lint_copy)
    finally:
        new.unlink()
    assert r.returncode != 0 and "scanner.newthing" in r.stdout, r.stdout


# -- backends through the registry ---------------------------------------------------------------
FAKE_BACKEND = '''
"""A third-party backend defined by a test: registered only through its entry point."""
import scanner.errors

def open_scanner(url, parsed, **kwargs):
    raise scanner.errors.DeviceNotFoundError(f"{url}: the test backend has no unit to open")

def list_units():
    return [{"url": "testbus://?unit=7", "serial": "TB0007"}]
'''


@pytest.fixture
def entry_point_backend(tmp_path, monkeypatch):
    """Install a distribution (dist-info + module) on sys.path that declares ``testbus://``."""
    (tmp_path / "testbus_backend.py").write_text(FAKE_BACKEND)
    dist = tmp_path / "testbus_backend-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: testbus-backend\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[sl_scanner.backends]\ntestbus = testbus_backend:open_scanner\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    sys.modules.pop("testbus_backend", None)


def test_sim_is_an_entry_point_backend() -> None:
    from importlib.metadata import entry_points

    from scanner.registry import BACKENDS

    assert "sim" not in BACKENDS  # the core names no simulator
    assert any(ep.name == "sim" for ep in entry_points(group="sl_scanner.backends"))


def test_devices_lists_every_registered_backend(entry_point_backend) -> None:
    import scanner
    from scanner.commands.devices import list_devices
    from scanner.errors import DeviceNotFoundError

    d = list_devices()
    by_backend = {u["backend"]: u for u in d["units"]}
    assert by_backend["testbus"]["serial"] == "TB0007" and by_backend["testbus"]["url"] == "testbus://?unit=7"
    assert "sim" in by_backend
    with pytest.raises(DeviceNotFoundError, match="test backend"):
        scanner.open("testbus://?unit=7")
    assert "sim" not in {u["backend"] for u in list_devices(include_sim=False)["units"]}


def test_broken_backend_is_reported_not_raised(tmp_path, monkeypatch) -> None:
    from scanner.registry import list_units

    dist = tmp_path / "broken-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[sl_scanner.backends]\nbroken = no_such_module_xyz:open\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    units = list_units()
    err = [u for u in units if u["backend"] == "broken"]
    assert err and "no_such_module_xyz" in err[0]["error"]
    assert any(u["backend"] == "sim" for u in units)


def test_capabilities_are_declared() -> None:
    from hil_sim.stripes import open_test_sim
    from scanner.capabilities import ExposureControl, SceneControl, SensorIdentity, capabilities

    with open_test_sim() as s:
        assert isinstance(s, ExposureControl) and isinstance(s, SceneControl)
        assert isinstance(s, SensorIdentity) and s.sensor_identity().bit_depth == 10
        assert capabilities(s) == ["exposure", "ground_truth", "guided_operator", "interlock_test", "laser",
                                   "scene_control",
                                   "scene_restore",
                                   "sensor_identity"]


def test_no_getattr_probing_of_device_features() -> None:
    """Outside the backends, device features are tested with isinstance on a capability class.

    scanner/usb/ is the USB backend's transport (pyusb / libusb objects, not Scanners) and is
    left out with the backends."""
    pattern = re.compile(r"(getattr|hasattr)\(\s*(self\.)?(scanner|dev|device|sc|unit)\b")
    offenders = []
    for pkg in ("scanner", "calibration", "daemon"):
        for f in (ROOT / pkg).rglob("*.py"):
            if "backends" in f.parts or (f.parent.name == "usb" and f.parent.parent.name == "scanner"):
                continue
            for n, line in enumerate(f.read_text().splitlines(), 1):
                if pattern.search(line):
                    offenders.append(f"{f.relative_to(ROOT)}:{n}: {line.strip()}")
    assert not offenders, "\n".join(offenders)
