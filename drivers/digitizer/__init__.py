"""The MakerBot-Digitizer-style laser turntable scanner: serial board, camera, optics.

- :mod:`drivers.digitizer.protocol`: the firmware's line codec (see ``PROTOCOL.md``).
- :mod:`drivers.digitizer.board`: the turntable/laser board over pyserial.
- :mod:`drivers.digitizer.camera`: UVC and simulated cameras.
- :mod:`drivers.digitizer.calibration`: calibration files (JSON, loaded by the station).
- :mod:`drivers.digitizer.calibrate`: the chessboard calibration routine.
- :mod:`drivers.digitizer.scanner`: :class:`DigitizerScanner`, the station's scanner.
- :mod:`drivers.digitizer.turntable`: what the scanner pipeline needs of a board; the
  board's dialect is the pluggable part (the BQ Ciclop's is :mod:`drivers.ciclop`).
"""
