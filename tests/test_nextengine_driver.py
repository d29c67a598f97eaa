"""The NextEngine-style driver: a contract suite (simulated device by default, real
hardware with ``--hw-url``) and one test per simulator fault knob."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import trimesh

from drivers.base import Scan, Scanner, scanner_from_config
from drivers.errors import (
    CaptureError,
    ChecksumError,
    DeviceDisconnectedError,
    DeviceError,
    DeviceNotFoundError,
    DeviceTimeoutError,
    DriverConfigError,
    ProtocolError,
)
from drivers.nextengine.scanner import NextEngineScanner
from simulators.clock import FakeClock
from simulators.nextengine.device import VirtualNextEngine
from simulators.nextengine.usbvirt import VirtualBackend
from simulators.workpiece import Workpiece

VIEWS = 4


@pytest.fixture(scope="module")
def part() -> Workpiece:
    """A 30 x 20 x 25 mm block with a ball carved out of one corner."""
    block = Workpiece.from_mesh(trimesh.creation.box(bounds=[[-15, -10, 0], [15, 10, 25]]))
    return block.carve_sphere([15, 10, 25], 8.0)


@pytest.fixture()
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture()
def device(part: Workpiece, clock: FakeClock) -> VirtualNextEngine:
    return VirtualNextEngine(part, clock=clock, seed=4)


@pytest.fixture()
def virtual(device: VirtualNextEngine) -> NextEngineScanner:
    return NextEngineScanner(backend=VirtualBackend([device]), views=VIEWS, timeout_ms=2000)


@pytest.fixture(params=["simulated", pytest.param("hardware", marks=pytest.mark.hardware)])
def scanner(request: pytest.FixtureRequest, hw_url: str | None, device: VirtualNextEngine):
    """The same contract for the simulated device and a real one (``--hw-url usb:VID:PID``)."""
    if request.param == "hardware":
        s = NextEngineScanner.from_config({"url": hw_url, "views": VIEWS})
    else:
        s = NextEngineScanner(backend=VirtualBackend([device]), views=VIEWS, timeout_ms=2000)
    yield s
    s.close()


# -- contract: holds for any unit ----------------------------------------------------------

def test_is_a_scanner(scanner: NextEngineScanner) -> None:
    assert isinstance(scanner, Scanner)


def test_open_identify_close_is_idempotent(scanner: NextEngineScanner) -> None:
    scanner.open()
    scanner.open()
    identity = scanner.identify()
    assert identity.driver == "nextengine" and identity.serial and identity.firmware
    scanner.close()
    scanner.close()
    with pytest.raises(DeviceError, match="not open"):
        scanner.identify()


def test_capture_returns_a_complete_scan(scanner: NextEngineScanner) -> None:
    seen: list[tuple[int, int]] = []
    with scanner:
        scan = scanner.capture(views=VIEWS, progress=lambda done, total: seen.append((done, total)))
    assert isinstance(scan, Scan)
    assert seen == [(k, VIEWS) for k in range(1, VIEWS + 1)]
    assert scan.views == VIEWS and scan.units == "mm" and scan.mode == "macro"
    cloud = scan.cloud
    assert len(cloud) > 1000 and np.isfinite(cloud.points).all()
    assert cloud.fields["view"].dtype == np.int32
    assert set(np.unique(cloud.fields["view"])) == set(range(VIEWS))
    np.testing.assert_allclose(np.linalg.norm(cloud.normals, axis=1), 1.0, atol=1e-3)
    assert scan.finished_s >= scan.started_s
    assert scan.identity.serial and scan.identity.calibration_hash
    assert scan.meta["angles_deg"] == pytest.approx([360.0 * k / VIEWS for k in range(VIEWS)], abs=0.02)


def test_capture_needs_open(scanner: NextEngineScanner) -> None:
    with pytest.raises(DeviceError, match="not open"):
        scanner.capture()


def test_turntable_position_is_tracked(scanner: NextEngineScanner) -> None:
    with scanner:
        assert scanner.move_turntable(90.0) == pytest.approx(90.0, abs=0.01)
        assert scanner.turntable_deg == pytest.approx(90.0, abs=0.01)
        scan = scanner.capture(views=2)
    # Captures start from where the table is.
    assert scan.meta["angles_deg"] == pytest.approx([90.0, 270.0], abs=0.02)


def test_wide_mode_and_range_images(scanner: NextEngineScanner) -> None:
    scanner.content = "range"
    with scanner:
        scan = scanner.capture(views=2, mode="wide")
    assert scan.mode == "wide" and scan.identity.profile == "wide"
    assert scan.cloud.normals is None and len(scan.cloud) > 100


# -- simulated device: the same cloud either way, timing, settings -------------------------

def test_views_land_on_the_part_in_the_turntable_frame(virtual: NextEngineScanner,
                                                        device: VirtualNextEngine,
                                                        part: Workpiece) -> None:
    import open3d as o3d

    with virtual:
        points = virtual.capture().cloud.points
        virtual.content = "range"
        ranged = virtual.capture().cloud.points
    placed = part.mesh.copy().apply_transform(device.pose)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(placed.vertices.astype(np.float32), placed.faces.astype(np.uint32))
    for cloud in (points, ranged):
        distance = np.abs(scene.compute_distance(cloud.astype(np.float32)).numpy())
        # Macro noise σ 0.1 mm: the median residual sits well under it, outliers aside.
        assert np.median(distance) < 0.1
        assert np.percentile(distance, 99) < 1.0


def test_device_time_is_spent_on_the_injected_clock(virtual: NextEngineScanner, clock: FakeClock,
                                                    device: VirtualNextEngine) -> None:
    with virtual:
        virtual.capture(views=VIEWS)
    # Three 90° steps at 360°/s plus four exposures.
    expected = 3 * 90.0 / device.timing.turntable_deg_per_s + VIEWS * device.timing.exposure_s
    assert clock.slept_s == pytest.approx(expected)


def test_raw_traffic_is_logged_on_the_wire_logger(virtual: NextEngineScanner,
                                                  caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.DEBUG, logger="drivers.nextengine.wire"), virtual:
        virtual.capture(views=1)
    wire = [r.getMessage() for r in caplog.records if r.name == "drivers.nextengine.wire"]
    assert any(m.startswith("ctrl IN  0x01") for m in wire)
    assert any(m.startswith("bulk IN 0x81") and "4e585346" in m for m in wire)


def test_config_is_checked() -> None:
    with pytest.raises(DriverConfigError) as info:
        NextEngineScanner.from_config({"url": "sim:///tmp/x.sock", "colour": "red"})
    assert info.value.key == "colour"
    for settings, key in [({}, "url"), ({"url": "ftp://x"}, "url"), ({"url": "sim://relative"}, "url"),
                          ({"url": "usb:zz:1"}, "url"), ({"url": "usb:0x1:0x2", "views": 0}, "views"),
                          ({"url": "usb:0x1:0x2", "mode": "tele"}, "mode"),
                          ({"url": "usb:0x1:0x2", "timeout_ms": 1.5}, "timeout_ms")]:
        with pytest.raises(DriverConfigError) as info:
            NextEngineScanner.from_config(settings)
        assert info.value.key == key
    real = NextEngineScanner.from_config({"url": "usb:0x04b4:0x1004:ABC123", "views": 12})
    assert (real.vendor_id, real.product_id, real.serial, real.views) == (0x04B4, 0x1004, "ABC123", 12)
    built = scanner_from_config({"driver": "nextengine", "url": "sim:///tmp/none.sock"})
    assert isinstance(built, NextEngineScanner)


def test_serial_selects_the_unit(part: Workpiece, clock: FakeClock) -> None:
    units = [VirtualNextEngine(part, clock=clock, serial=s) for s in ("NXS-A", "NXS-B")]
    backend = VirtualBackend(units)
    with NextEngineScanner(backend=backend, serial="NXS-B") as s:
        assert s.identify().serial == "NXS-B"
    with pytest.raises(DeviceNotFoundError, match="serial NXS-C"):
        NextEngineScanner(backend=backend, serial="NXS-C").open()


# -- one test per fault knob: detected, reported, no partial scan, recovered on open() ------

def _recovers(scanner: NextEngineScanner) -> None:
    with pytest.raises(DeviceError, match="not open"):
        scanner.capture()  # the failed capture closed the device
    scanner.open()
    scan = scanner.capture(views=VIEWS)
    assert len(np.unique(scan.cloud.fields["view"])) == VIEWS
    scanner.close()


@pytest.mark.parametrize(("knob", "error", "text"), [
    ("stall_at_view", CaptureError, "stalled the endpoint"),
    ("silent_at_view", DeviceTimeoutError, "no answer within 2000 ms while capturing"),
    ("drop_at_view", DeviceDisconnectedError, "went away while capturing"),
    ("corrupt_crc_at_view", ChecksumError, "CRC-32 mismatch"),
    ("short_frame_at_view", ProtocolError, "short frame"),
])
def test_fault_is_detected_and_recovered(virtual: NextEngineScanner, device: VirtualNextEngine,
                                         knob: str, error: type, text: str) -> None:
    virtual.open()
    device.set_faults(**{knob: 2})
    progress: list[int] = []
    with pytest.raises(error, match=text):
        virtual.capture(views=VIEWS, progress=lambda done, total: progress.append(done))
    assert progress == [1, 2]  # two views arrived; the scan was not returned
    assert device.faults.as_dict()[knob] is None  # one-shot knob
    _recovers(virtual)


def test_unplugged_device_is_not_found_until_plugged_back(virtual: NextEngineScanner,
                                                          device: VirtualNextEngine) -> None:
    device.set_faults(unplugged=True)
    with pytest.raises(DeviceNotFoundError, match="no scanner 1209:0007"):
        virtual.open()
    device.set_faults(unplugged=False)
    virtual.open()
    assert virtual.identify().serial == device.serial
    virtual.close()


def test_unplug_while_open(virtual: NextEngineScanner, device: VirtualNextEngine) -> None:
    virtual.open()
    device.set_faults(unplugged=True)
    with pytest.raises(DeviceDisconnectedError):
        virtual.capture()
    virtual.close()
    device.set_faults(unplugged=False)
    _recovers(virtual)


def test_unknown_fault_knob_is_refused(device: VirtualNextEngine) -> None:
    with pytest.raises(ValueError, match="unknown fault knob 'melt'"):
        device.set_faults(melt=1)
    with pytest.raises(ValueError, match="view index"):
        device.set_faults(stall_at_view=-1)


# -- stopping a capture from outside --------------------------------------------------------

def test_close_from_another_thread_abandons_the_capture(virtual: NextEngineScanner,
                                                        device: VirtualNextEngine) -> None:
    import threading

    closer: list[threading.Thread] = []

    def progress(done: int, total: int) -> None:
        if done == 2:  # shutdown arrives mid-scan
            closer.append(threading.Thread(target=virtual.close))
            closer[0].start()
            closer[0].join(timeout=0.2)  # it waits for the capture to let go
            assert closer[0].is_alive()

    virtual.open()
    with pytest.raises(CaptureError, match="aborted by the host after view 2 of 4"):
        virtual.capture(views=VIEWS, progress=progress)
    closer[0].join(timeout=10)
    assert not closer[0].is_alive()
    state = device.state()
    assert state["captures"] == 0 and not state["capturing"]  # the unit was told to stop
    _recovers(virtual)


def test_a_failing_progress_callback_still_stops_the_unit(virtual: NextEngineScanner,
                                                          device: VirtualNextEngine) -> None:
    def progress(done: int, total: int) -> None:
        raise RuntimeError("display went away")

    virtual.open()
    with pytest.raises(RuntimeError, match="display went away"):
        virtual.capture(views=VIEWS, progress=progress)
    assert not device.state()["capturing"]
    _recovers(virtual)
