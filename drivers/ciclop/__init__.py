"""The BQ Ciclop: a turntable laser scanner whose board runs the open Horus 0.2 firmware.

- :mod:`drivers.ciclop.protocol`: the firmware's line codec (see ``PROTOCOL.md``).
- :mod:`drivers.ciclop.board`: :class:`CiclopBoard`, the Horus board over pyserial.
- :mod:`drivers.ciclop.scanner`: :class:`CiclopScanner`, the station's scanner; the camera,
  stripe extraction, triangulation and calibration are the Digitizer-style driver's.
"""
