"""Simulated devices that speak the drivers' bytes from the other end.

They run over a simulated workpiece on a simulated turntable and are seeded
and clock-injected, so tests are repeatable and fast.
"""
