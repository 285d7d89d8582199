"""Shared pytest fixtures: everything runs without hardware."""

from __future__ import annotations

import os

# numba's on-disk cache lives beside the sources; keep threading predictable on CI's 2 cores
os.environ.setdefault("NUMBA_NUM_THREADS", str(min(2, os.cpu_count() or 1)))
os.environ.setdefault("NUMBA_THREADING_LAYER_PRIORITY", "omp tbb workqueue")  # as scanner sets it

import sys
from pathlib import Path

# test helper modules (sim_sources, selftest_fakes, synth) import by bare name and as tests.X
_here = str(Path(__file__).resolve().parent)
if _here not in sys.path:
    sys.path.insert(0, _here)

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def rig():
    """The simulated unit's true calibration (``hil_sim.rig.default_rig``; full 1280x800 cameras).
    Modules that need another rig (a shrunk one) override this fixture."""
    from hil_sim.rig import default_rig

    return default_rig()


@pytest.fixture(scope="session")
def board_scene(rig):
    """The ChArUco board under flood light in front of the true rig (2x supersampled)."""
    from hil_sim.board import BoardScene

    return BoardScene(rig, supersample=2)


@pytest.fixture
def make_daemon(tmp_path):
    """Start daemons on ipc:// endpoints in ``tmp_path`` with a fake unit; stopped at teardown.

    ``make_daemon(device=None, processor=None, **config)``: ``device`` a
    :class:`tests.daemon_fakes.FakeDevice` (default: a new one), ``processor`` (default:
    ``marker_processor()``), ``config``: :func:`tests.daemon_fakes.ipc_config` overrides."""
    from daemon.core import Daemon
    from tests.daemon_fakes import FakeDevice, ipc_config, marker_processor

    started = []

    def make(device=None, *, processor=None, **config):
        dev = device if device is not None else FakeDevice()
        d = Daemon(ipc_config(tmp_path, **config), opener=dev.opener,
                   processor=processor if processor is not None else marker_processor())
        d.start()
        started.append(d)
        return d

    yield make
    for d in reversed(started):
        d.stop()


@pytest.fixture(scope="session")
def pg_server():
    """A real PostgreSQL server for the session (tests/pg_server.py: initdb in a temp folder, unix
    socket only, run as the ``postgres`` user under root); skipped only if the binaries are missing
    (``./run`` installs Debian's ``postgresql`` package)."""
    from tests.pg_server import PgServer, find_pg_bin

    pytest.importorskip("psycopg", reason="psycopg 3 missing: pip install -e '.[postgres]'")
    bin_dir = find_pg_bin()
    if bin_dir is None:
        pytest.skip("PostgreSQL server binaries (initdb, postgres) not found under /usr/lib/postgresql/*/bin "
                    "or on PATH: run ./run (installs Debian's postgresql) or apt-get install postgresql")
    srv = PgServer(bin_dir).start()
    yield srv
    srv.stop()
