"""The simulated Digitizer-style scanner: DGZ firmware on a pty, a rendered camera on a socket.

- :mod:`simulators.digitizer.firmware`: the board's firmware (parses on its own) and its fault knobs.
- :mod:`simulators.digitizer.scene`: the bench's true optics and the ray-cast frames.
- :mod:`simulators.digitizer.camera`: the camera's socket server.
- :mod:`simulators.digitizer.bench`: all of it over a watched workpiece file.
- :mod:`simulators.digitizer.cli`: ``station simulate digitizer``.
"""
