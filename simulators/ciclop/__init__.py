"""The far end of the BQ Ciclop: the Horus 0.2 firmware on a pty, the camera on a socket."""
