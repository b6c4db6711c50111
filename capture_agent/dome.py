"""pyusb driver for the polarized light dome (vendor protocol in ``capture_agent.protocol``).

Usage::

    from capture_agent.dome import Dome
    with Dome.open(rig="dome12") as dome:           # first dome on USB 1209:4d47
        print(dome.identity.vendor, dome.identity.firmware_version)
        dome.set_pattern(Pattern.uniform(12, 65535, Polarizer.PARALLEL))
        n = dome.trigger(0.01)                       # arm one 10 ms exposure
        dome.wait_ready()

``Dome.open(backend=SimulatedDomeBackend(...))`` runs the same code on the simulated dome.

Every transfer has a timeout; timeouts, spurious stalls, corrupt answers and transient device
errors (busy, frame CRC) are retried ``retries`` times with exponential backoff; the device's
latched error code is read after a stall and turned into a ``DomeDeviceError`` that names it.
A TRIGGER is only retried when the exposure counter shows the first one did not happen, so a
lost answer never gives a double exposure. Errors are ``DomeError`` subclasses:

``DomeNotFoundError``      no dome on the bus (or no libusb, or no permission)
``DomeBusyError``          the dome stays busy, or another program holds it
``DomeDisconnectedError``  the dome went away (unplugged, powered off)
``DomeTimeoutError``       no answer within the timeout, after retries
``DomeProtocolError``      an answer that does not decode (length, magic, CRC, echo) after retries
``DomeDeviceError``        the dome refused a request; ``.code`` is its ``ErrorCode``
``DomeHardwareError``      a hardware fault latched by the dome (interlock, overtemperature, ...)
"""

from __future__ import annotations

import errno
import logging
import time
from collections.abc import Callable
from typing import Any, Self, TypeVar

import usb.core
import usb.util

from capture_agent import protocol as P
from capture_agent.channels import channel_layout

log = logging.getLogger(__name__)
T = TypeVar("T")


class DomeError(Exception):
    """Any failure talking to the light dome."""


class DomeNotFoundError(DomeError):
    pass


class DomeBusyError(DomeError):
    pass


class DomeDisconnectedError(DomeError):
    pass


class DomeTimeoutError(DomeError):
    pass


class DomeProtocolError(DomeError):
    pass


class DomeDeviceError(DomeError):
    """The dome refused a request and latched ``code``."""

    def __init__(self, code: P.ErrorCode, request: str):
        self.code = P.ErrorCode(code)
        self.request = request
        super().__init__(f"dome refused {request}: {P.ERROR_TEXT.get(self.code, 'error')} "
                         f"(code 0x{int(self.code):02x} {self.code.name})")


class DomeHardwareError(DomeDeviceError):
    pass


class _Stalled(Exception):
    pass


class _Retry(Exception):
    """An attempt that failed in a way worth trying again; ``error`` is raised if none is left."""

    def __init__(self, error: DomeError):
        self.error = error


def _errno_of(exc: usb.core.USBError) -> int | None:
    if exc.errno is not None:
        return exc.errno
    # libusb0 and openusb backends: fall back to libusb-1.0 codes where given.
    return {-1: errno.EIO, -3: errno.EACCES, -4: errno.ENODEV, -6: errno.EBUSY, -7: errno.ETIMEDOUT,
            -9: errno.EPIPE}.get(exc.backend_error_code or 0)


def find_domes(*, backend: Any = None) -> list[usb.core.Device]:
    """All domes on the bus (vendor id 0x1209, product id 0x4d47)."""
    try:
        return list(usb.core.find(find_all=True, idVendor=P.VENDOR_ID, idProduct=P.PRODUCT_ID,
                                  backend=backend))
    except usb.core.NoBackendError:
        raise DomeNotFoundError("no USB backend: install libusb-1.0 (apt install libusb-1.0-0)") from None


class Dome:
    """One light dome, opened and identified.

    Parameters
    ----------
    device : the ``usb.core.Device`` (see ``Dome.open`` for discovery).
    rig : the rig's calibration (``services.rigs.Rig``, a rig file path or a bundled name);
        its light count must match the dome's.
    timeout_ms : timeout of each control transfer.
    retries : extra attempts after a timeout, stall, corrupt answer or transient refusal.
    backoff_s : first retry delay; doubles with each attempt.
    ready_timeout_s : how long ``wait_ready`` (and a command refused as busy) waits.
    """

    def __init__(self, device: usb.core.Device, *, rig: Any = None, timeout_ms: int = 500,
                 retries: int = 3, backoff_s: float = 0.005, ready_timeout_s: float = 5.0,
                 sleep: Callable[[float], None] = time.sleep):
        self.device = device
        self.timeout_ms = int(timeout_ms)
        self.retries = int(retries)
        self.backoff_s = float(backoff_s)
        self.ready_timeout_s = float(ready_timeout_s)
        self._sleep = sleep
        self._claimed = False
        self._setup()
        self.identity = self.identify()
        if self.identity.protocol != P.PROTOCOL_VERSION:
            raise DomeProtocolError(f"dome speaks protocol version {self.identity.protocol}, "
                                    f"this driver version {P.PROTOCOL_VERSION}: update the agent or the firmware")
        if not self.identity.vendor.startswith(P.VENDOR_STRING):
            raise DomeProtocolError(f"device 1209:4d47 identifies as {self.identity.vendor!r}, "
                                    f"not a {P.VENDOR_STRING!r}")
        self.rig = None
        if rig is not None:
            self.rig = _load_rig(rig)
            channels = channel_layout(self.rig).n_channels
            if channels != self.identity.n_lights:
                raise DomeError(f"rig {self.rig.id!r} needs {channels} channels (its lights and flash) but "
                                f"the dome (serial {self.identity.serial}) has {self.identity.n_lights}: "
                                "wrong rig file?")

    # -- discovery -------------------------------------------------------------------------
    @classmethod
    def open(cls, *, backend: Any = None, serial: str | None = None, **kwargs: Any) -> Dome:
        """Find a dome by vendor and product id (and serial number, when several are attached)."""
        devices = find_domes(backend=backend)
        if not devices:
            raise DomeNotFoundError(
                f"no light dome found on USB (vendor 0x{P.VENDOR_ID:04x}, product 0x{P.PRODUCT_ID:04x}): "
                "is it plugged in and powered, and may this user open it (udev rule)?")
        if serial is not None:
            matching = []
            for dev in devices:
                try:
                    if dev.serial_number == serial:
                        matching.append(dev)
                except (usb.core.USBError, ValueError):
                    continue
            if not matching:
                raise DomeNotFoundError(f"no light dome with serial {serial!r} among {len(devices)} found")
            devices = matching
        elif len(devices) > 1:
            log.warning("%d domes found; using the first (pass serial= to choose)", len(devices))
        return cls(devices[0], **kwargs)

    def _setup(self) -> None:
        try:
            try:
                cfg = self.device.get_active_configuration()
            except usb.core.USBError:
                cfg = None
            if cfg is None or cfg.bConfigurationValue != 1:
                self.device.set_configuration(1)
            usb.util.claim_interface(self.device, P.INTERFACE)
            self._claimed = True
        except usb.core.USBError as exc:
            code = _errno_of(exc)
            if code == errno.EBUSY:
                raise DomeBusyError("the light dome is in use by another program (interface claimed)") from None
            if code == errno.EACCES:
                raise DomeNotFoundError("no permission to open the light dome: install the udev rule "
                                        "(docs/capture-agent.md) or run as a member of group plugdev") from None
            if code == errno.ENODEV:
                raise DomeDisconnectedError("the light dome went away while opening it") from None
            raise DomeError(f"cannot open the light dome: {exc}") from None

    def close(self) -> None:
        """Release the interface and the handle (safe to call twice, or after an unplug)."""
        try:
            if self._claimed:
                usb.util.release_interface(self.device, P.INTERFACE)
        except usb.core.USBError:
            pass
        finally:
            self._claimed = False
            usb.util.dispose_resources(self.device)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- transfers -------------------------------------------------------------------------
    def _ctrl(self, bm: int, request: int, data_or_length: Any) -> Any:
        """One control transfer; USB errors mapped to ``_Stalled``, ``_Retry`` or ``DomeError``."""
        name = P.Request(request).name if request in tuple(P.Request) else f"0x{request:02x}"
        try:
            return self.device.ctrl_transfer(bm, request, 0, 0, data_or_length, timeout=self.timeout_ms)
        except usb.core.USBTimeoutError:
            raise _Retry(DomeTimeoutError(
                f"the light dome did not answer {name} within {self.timeout_ms} ms")) from None
        except usb.core.USBError as exc:
            code = _errno_of(exc)
            if code == errno.EPIPE:
                raise _Stalled() from None
            if code == errno.ENODEV:
                raise DomeDisconnectedError(f"the light dome was disconnected ({name}: {exc})") from None
            if code == errno.ETIMEDOUT:
                raise _Retry(DomeTimeoutError(f"the light dome did not answer {name}")) from None
            if code == errno.EIO and not find_domes(backend=self.device.backend):
                raise DomeDisconnectedError(f"the light dome was disconnected ({name}: {exc})") from None
            raise _Retry(DomeError(f"USB error on {name}: {exc}")) from None

    def _attempts(self, name: str, once: Callable[[], T]) -> T:
        last: DomeError | None = None
        for attempt in range(self.retries + 1):
            if attempt:
                self._sleep(self.backoff_s * (2 ** (attempt - 1)))
            try:
                return once()
            except _Retry as retry:
                last = retry.error
                log.debug("dome %s: attempt %d failed: %s", name, attempt + 1, last)
        assert last is not None
        raise last

    def _refused(self, name: str) -> None:
        """After a stall: read the latched error; raise it, or ``_Retry`` if it is transient."""
        status = self._read_status_once()
        code = status.error
        if code == P.ErrorCode.OK:
            raise _Retry(DomeProtocolError(f"the light dome stalled {name} without an error code"))
        self._clear_error_once()
        if code == P.ErrorCode.BUSY:
            self._wait_ready_once()
            raise _Retry(DomeBusyError(f"the light dome was busy ({name})"))
        if code == P.ErrorCode.BAD_CRC:
            raise _Retry(DomeDeviceError(code, name))
        if code.hardware:
            raise DomeHardwareError(code, name)
        raise DomeDeviceError(code, name)

    def _in_once(self, request: P.Request, payload_size: int) -> bytes:
        try:
            data = self._ctrl(P.BM_IN, request, P.frame_size(payload_size))
        except _Stalled:
            self._refused(request.name)
            raise AssertionError("unreachable")
        try:
            return P.decode_frame(bytes(data), request=request)
        except P.FrameError as exc:
            raise _Retry(DomeProtocolError(f"bad answer to {request.name}: {exc}")) from None

    def _in(self, request: P.Request, payload_size: int) -> bytes:
        return self._attempts(request.name, lambda: self._in_once(request, payload_size))

    def _out_once(self, request: P.Request, payload: bytes | None) -> None:
        data = P.encode_frame(request, payload) if payload is not None else None
        try:
            n = self._ctrl(P.BM_OUT, request, data)
        except _Stalled:
            self._refused(request.name)
            raise AssertionError("unreachable")
        if data is not None and n != len(data):
            raise _Retry(DomeProtocolError(f"{request.name}: the dome took {n} of {len(data)} bytes"))

    def _out(self, request: P.Request, payload: bytes | None) -> None:
        self._attempts(request.name, lambda: self._out_once(request, payload))

    def _read_status_once(self) -> P.Status:
        # Used inside error handling: one plain attempt, a stall here is a protocol error.
        try:
            data = self._ctrl(P.BM_IN, P.Request.STATUS, P.frame_size(P.STATUS_PAYLOAD.size))
            return P.Status.unpack(P.decode_frame(bytes(data), request=P.Request.STATUS))
        except _Stalled:
            raise _Retry(DomeProtocolError("the light dome stalled STATUS")) from None
        except P.FrameError as exc:
            raise _Retry(DomeProtocolError(f"bad answer to STATUS: {exc}")) from None

    def _clear_error_once(self) -> None:
        try:
            self._ctrl(P.BM_OUT, P.Request.CLEAR_ERROR, None)
        except _Stalled:
            raise _Retry(DomeProtocolError("the light dome stalled CLEAR_ERROR")) from None

    def _wait_ready_once(self) -> P.Status:
        deadline = time.monotonic() + self.ready_timeout_s
        while True:
            status = self._read_status_once()
            if status.state != P.State.BUSY:
                return status
            if time.monotonic() > deadline:
                raise DomeBusyError(f"the light dome stayed busy for {self.ready_timeout_s:g} s "
                                    "(stuck exposure?)")
            self._sleep(min(max(status.busy_remaining_us * 1e-6, 0.0005), 0.02))

    # -- commands --------------------------------------------------------------------------
    def identify(self) -> P.Identity:
        """Vendor string, firmware version, protocol version, light count and serial number."""
        payload = self._in(P.Request.IDENTIFY, P.IDENTIFY_PAYLOAD.size)
        try:
            return P.Identity.unpack(payload)
        except P.FrameError as exc:
            raise DomeProtocolError(f"bad IDENTIFY answer: {exc}") from None

    def status(self) -> P.Status:
        payload = self._in(P.Request.STATUS, P.STATUS_PAYLOAD.size)
        try:
            return P.Status.unpack(payload)
        except P.FrameError as exc:
            raise DomeProtocolError(f"bad STATUS answer: {exc}") from None

    @property
    def n_lights(self) -> int:
        return self.identity.n_lights

    def get_pattern(self) -> P.Pattern:
        """The pattern the dome holds now (what the next exposure will show)."""
        payload = self._in(P.Request.GET_PATTERN, P.pattern_payload_size(self.n_lights))
        try:
            pattern = P.Pattern.unpack(payload)
        except P.FrameError as exc:
            raise DomeProtocolError(f"bad GET_PATTERN answer: {exc}") from None
        if pattern.n_lights != self.n_lights:
            raise DomeProtocolError(f"GET_PATTERN gave {pattern.n_lights} lights, expected {self.n_lights}")
        return pattern

    def set_light(self, light: int, intensity: int, polarizer: P.Polarizer | str) -> None:
        """Set one light's drive level (0..65535) and polarizer state."""
        if not 0 <= light < self.n_lights:
            raise ValueError(f"light must be in 0..{self.n_lights - 1}, got {light}")
        if not 0 <= int(intensity) <= P.MAX_INTENSITY:
            raise ValueError(f"intensity must be in 0..{P.MAX_INTENSITY}, got {intensity}")
        pol = P.Polarizer.from_name(polarizer) if isinstance(polarizer, str) else P.Polarizer(polarizer)
        self._out(P.Request.SET_LIGHT, P.SET_LIGHT_PAYLOAD.pack(light, int(intensity), int(pol)))

    def set_pattern(self, pattern: P.Pattern, *, verify: bool = False) -> None:
        """Set all lights at once (one transfer); ``verify`` reads it back."""
        if pattern.n_lights != self.n_lights:
            raise ValueError(f"pattern has {pattern.n_lights} lights, the dome {self.n_lights}")
        self._out(P.Request.SET_PATTERN, pattern.pack())
        if verify:
            got = self.get_pattern()
            if got != pattern:
                raise DomeProtocolError("the pattern read back differs from the one set")

    def all_off(self) -> None:
        self.set_pattern(P.Pattern.uniform(self.n_lights, 0, P.Polarizer.OFF))

    def trigger(self, exposure_s: float) -> int:
        """Arm one exposure of ``exposure_s`` seconds; returns the dome's exposure number.

        A retry after a timeout first reads the exposure counter, so the dome never fires twice.
        """
        exposure_us = round(float(exposure_s) * 1e6)
        if not 0 < exposure_us <= P.MAX_EXPOSURE_US:
            raise ValueError(f"exposure_s must be in (0, {P.MAX_EXPOSURE_US / 1e6:g}] s, got {exposure_s}")
        before = self.status()
        if before.state == P.State.BUSY:
            before = self.wait_ready()
        payload = P.TRIGGER_PAYLOAD.pack(exposure_us)

        def once() -> int:
            try:
                self._out_once(P.Request.TRIGGER, payload)
            except _Retry:
                now = self._read_status_once()
                if now.exposures > before.exposures:
                    return now.exposures  # it fired; only the answer was lost
                raise
            return before.exposures + 1

        return self._attempts("TRIGGER", once)

    def wait_ready(self, timeout_s: float | None = None) -> P.Status:
        """Poll STATUS until the dome is not busy; raise ``DomeBusyError`` after the timeout."""
        saved = self.ready_timeout_s
        if timeout_s is not None:
            self.ready_timeout_s = float(timeout_s)
        try:
            status = self._attempts("STATUS", self._wait_ready_once)
        finally:
            self.ready_timeout_s = saved
        if status.state == P.State.ERROR:
            code = status.error
            self.clear_error()
            cls = DomeHardwareError if code.hardware else DomeDeviceError
            raise cls(code, "exposure")
        return status

    def clear_error(self) -> None:
        self._attempts("CLEAR_ERROR", self._clear_error_once)


def _load_rig(rig: Any) -> Any:
    if hasattr(rig, "lights"):
        return rig
    from services.rigs import load_rig

    return load_rig(rig)
