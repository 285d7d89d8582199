"""Device backends shipped with the driver, one module per backend.

- :mod:`scanner.backends.usb` - our sensor board (pyusb) plus the projector (pyserial): ``usb://``
- :mod:`scanner.backends.oak` - a Luxonis OAK stereo module plus our projector: ``oak://``
- :mod:`scanner.backends.replay` - recorded capture folders played back: ``replay://``
- :mod:`scanner.backends.common` - what those share (scan settings, URL parameters, profiles)

The simulator's ``sim://`` lives in ``hil_sim`` and registers itself through the
``sl_scanner.backends`` entry point, as any third-party backend does.  Each backend module
provides an opener (``open_*_scanner(url, parsed, **kwargs)``) and ``list_units()``; the
registry (:mod:`scanner.registry`) imports them lazily.  Optional features are declared with
the classes of :mod:`scanner.capabilities`.
"""
