"""The stripe projector: serial protocol v1 (:mod:`.protocol`) and its client (:mod:`.client`)."""

from scanner.projector.client import ProjectorEvent, SerialProjector, pack_profile
from scanner.projector.protocol import PROTOCOL_VERSION, Fault, Limits, SeqFrame, Status

__all__ = [
    "PROTOCOL_VERSION",
    "Fault",
    "Limits",
    "ProjectorEvent",
    "SeqFrame",
    "SerialProjector",
    "Status",
    "pack_profile",
]
