"""Our sensor board over USB: protocol v1 (:mod:`.protocol`) and the pyusb driver (:mod:`.driver`)."""

from scanner.usb.protocol import pack_raw10, unpack_raw10

__all__ = ["pack_raw10", "unpack_raw10"]
