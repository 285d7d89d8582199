"""The bring-up viewer: a live web page for the scanner (``scanner viewer``), docs/viewer.md.

An application (layer 4): it talks to the unit only through the daemon's control API and
stream (:class:`scanner.client.ScannerClient`, docs/stream.md); with ``--device`` it starts
the daemon in-process first.  :mod:`scanner.viewer.packets` packs what the page receives,
:mod:`scanner.viewer.bridge` feeds it from the daemon, :mod:`scanner.viewer.server` serves the
page (aiohttp: HTTP + WebSocket) from ``static/``.
"""

from scanner.viewer.server import ViewerServer

__all__ = ["ViewerServer"]
