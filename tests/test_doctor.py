"""``scanner doctor``: passes on sim://, names each fault of the bring-up fakes and its fix."""

from __future__ import annotations

import errno
import json

import pytest

from hil_sim.usblink import UsbLink, usb2_link
from scanner.cli import main
from scanner.commands.doctor import pair_unit, run_checks
from scanner.usb.pairing import PairRecord, pairing_offset
from tests.sim_sources import make_usb_unit

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def units():
    made = []
    yield made
    for u in made:
        u.close()


@pytest.fixture
def rules(tmp_path):
    """A rules directory holding the packaged rules file (as if installed)."""
    from scanner.commands.doctor import PACKAGED_RULES

    d = tmp_path / "rules.d"
    d.mkdir()
    (d / PACKAGED_RULES.name).write_text(PACKAGED_RULES.read_text())
    return (str(d),)


def _by_name(checks):
    return {c.name: c for c in checks}


def _usb(unit, port=None):
    return f"usb://?serial={unit.serial}&projector={port or unit.pty.path}"


def test_sim_passes_every_check(capsys) -> None:
    assert main(["doctor", "--device", "sim://", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] and {c["status"] for c in out["checks"]} <= {"pass", "skip"}
    names = {c["name"] for c in out["checks"] if c["status"] == "pass"}
    want = {"libusb", "permissions", "link speed", "projector pairing", "calibration", "interlock cut-off"}
    assert want <= names


def test_healthy_usb_unit_passes(units, rules) -> None:
    unit = make_usb_unit()
    units.append(unit)
    checks = run_checks(_usb(unit), rules_dirs=rules, usb_backend=unit.backend)
    assert not [c for c in checks if c.status == "fail"], checks


def test_no_udev_rules(units, tmp_path) -> None:
    unit = make_usb_unit()
    units.append(unit)
    c = _by_name(run_checks(_usb(unit), rules_dirs=(str(tmp_path),), usb_backend=unit.backend))["udev rules"]
    assert c.status == "fail" and "not installed" in c.detail and "udevadm" in c.fix


def test_eacces(units, rules) -> None:
    unit = make_usb_unit(link=UsbLink(open_errno=errno.EACCES))
    units.append(unit)
    c = _by_name(run_checks(_usb(unit), rules_dirs=rules, usb_backend=unit.backend))["permissions"]
    assert c.status == "fail" and "EACCES" in c.detail and "udevadm" in c.fix


def test_usb2_link(units, rules) -> None:
    unit = make_usb_unit(link=usb2_link(), image_size=(1280, 800))
    units.append(unit)
    c = _by_name(run_checks(_usb(unit), rules_dirs=rules, usb_backend=unit.backend))["link speed"]
    assert c.status == "fail" and "USB 2.0" in c.detail and "USB 3 port" in c.fix


def test_wrong_projector_paired(units, rules) -> None:
    a, b = make_usb_unit("UNITA"), make_usb_unit("UNITB")
    units += [a, b]
    checks = run_checks(_usb(a, b.pty.path), rules_dirs=rules, usb_backend=a.backend)
    c = _by_name(checks)["projector pairing"]
    assert c.status == "fail" and "UNITBP" in c.detail and "--pair" in c.fix


def test_unpaired_board_and_the_pair_fix(units, rules) -> None:
    unit = make_usb_unit()
    units.append(unit)
    off = pairing_offset(len(unit.board.eeprom))
    unit.board.eeprom[off : off + PairRecord.SIZE] = b"\xff" * PairRecord.SIZE
    c = _by_name(run_checks(_usb(unit), rules_dirs=rules, usb_backend=unit.backend))["projector pairing"]
    assert c.status == "fail" and "no pairing record" in c.detail and "--pair" in c.fix
    assert "USBSIM01P" in pair_unit(_usb(unit), usb_backend=unit.backend)
    c = _by_name(run_checks(_usb(unit), rules_dirs=rules, usb_backend=unit.backend))["projector pairing"]
    assert c.status == "pass"
