"""The capture daemon: scan sequencing, ZeroMQ stream + control API, CURVE auth, health.

``Daemon(DaemonConfig(...)).run()`` (or ``scanner daemon --device URL``); see docs/stream.md
for the wire format and the control API.
"""

from __future__ import annotations

from daemon.config import DaemonConfig, load_config
from daemon.core import Daemon, State, default_processor

__all__ = ["Daemon", "DaemonConfig", "State", "default_processor", "load_config"]
