"""Hardware: scanners and trigger inputs, bytes in, typed values out.

Every driver raises only errors from :mod:`drivers.errors`; library
exceptions (pyusb, pyserial, evdev, OS errors) are translated at the
boundary with ``raise ... from exc``.
"""
