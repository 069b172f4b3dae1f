"""The device-error hierarchy shared by every back-end, real or simulated.

Each exception carries the device name it came from and, where the hardware gave one, the
original vendor code and text, so the runner can react uniformly (stop, safe state, report).

    DeviceError
    ├── ConnectionLost      the device vanished (USB unplugged, port closed, session gone)
    ├── DeviceTimeout       no (complete) reply within the timeout
    ├── ReplyError       a garbled, stale or unexpected reply
    ├── LimitExceeded       a request outside travel / velocity / pressure / input range
    ├── NotReady            the device cannot do this now (not referenced, servo off, busy)
    ├── StageFault          a stage stopped or lost control without being told to
    │   ├── MotionError         position error too large: the servo switched off (1024)
    │   └── LimitSwitchError    the stage drove into a limit switch and stopped there (216)
    ├── BufferOverflow      samples were lost because nobody read them in time
    ├── DeviceNotAvailable  the vendor library/runtime is missing, or the configured device
    │                       or channel does not exist
    └── WrongDevice         a reconnect reached another device than the one first connected
                            (identity or serial number differs): it is never commanded
"""
from __future__ import annotations


class DeviceError(Exception):
    """Base class of every device failure.

    Attributes:
        device: name of the device (as in the rig configuration) or back-end.
        code: the vendor's error code (int) when there is one, else None.
        vendor_text: the vendor's description of ``code`` when known.
    """

    def __init__(self, message: str, *, device: str = "", code: int | None = None,
                 vendor_text: str = ""):
        self.device = device
        self.code = code
        self.vendor_text = vendor_text
        parts = [f"{device}: {message}" if device else message]
        if code is not None:
            parts.append(f"(code {code}{': ' + vendor_text if vendor_text else ''})")
        super().__init__(" ".join(parts))


class ConnectionLost(DeviceError):
    """The device went away: port closed, USB unplugged, SDK session lost."""


class DeviceTimeout(DeviceError):
    """No complete reply or no data within the configured timeout."""


class ReplyError(DeviceError):
    """A reply that could not be parsed, came from the wrong command, or is stale."""


class LimitExceeded(DeviceError):
    """A request (position, velocity, pressure, voltage) outside the device's limits."""


class NotReady(DeviceError):
    """The device is not in a state to do this (not referenced, servo off, calibrating)."""


class StageFault(DeviceError):
    """A stage stopped, or lost closed-loop control, without being told to (the controller
    found it during a move). The first one of a motion is its cause: later errors (e.g. a
    refused move) are consequences and never replace it."""


class MotionError(StageFault):
    """Position error too large: the servo was switched off (PI error 1024). A recovery
    switches the servo on again (the axis stays referenced)."""


class LimitSwitchError(StageFault):
    """The stage drove into a limit switch; motion stopped there (PI error 216). A recovery
    clears it; then move away from the switch."""


class BufferOverflow(DeviceError):
    """Samples were lost because the acquisition buffer overflowed.

    Attributes:
        samples_kept: how many samples read before the overflow were kept and delivered.
    """

    def __init__(self, message: str, *, samples_kept: int = 0, device: str = "",
                 code: int | None = None, vendor_text: str = ""):
        self.samples_kept = samples_kept
        super().__init__(message, device=device, code=code, vendor_text=vendor_text)


class DeviceNotAvailable(DeviceError):
    """The back-end cannot be used here: vendor library or runtime missing, or the configured
    device/channel does not exist."""


class WrongDevice(DeviceError):
    """A (re)connect reached a device whose identity or serial number differs from the one
    this back-end first connected to (e.g. another controller took over the port name after
    an unplug). Nothing is sent to it after the identity query; the port is closed.

    Attributes:
        expected: identity first connected to (e.g. ``"C-863.11 s/n 0123456789"``).
        found: identity that answered now.
    """

    def __init__(self, message: str, *, expected: str = "", found: str = "", device: str = "",
                 code: int | None = None, vendor_text: str = ""):
        self.expected = expected
        self.found = found
        super().__init__(message, device=device, code=code, vendor_text=vendor_text)
