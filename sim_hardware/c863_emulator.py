"""The PI C-863 controller model (:mod:`sim_hardware.c863_model`) served to GCS clients on a
pseudo-terminal (``/dev/pts/N``, opened like any serial port) or on a loopback TCP socket
(``socket://127.0.0.1:PORT``, as a serial-to-network adapter), by a background thread, with
fault switches: drop, garble or delay replies; unplug/replug the port; trip a motion error
(1024) or a limit switch (216).

"Unplug" is honest: only the link goes; the controller keeps its state and a move in
progress continues to its target (the motion runs on the controller's clock), as a real
C-863 does when its USB cable is pulled.

Nothing here comes from ``drivers``: the emulator is an independent witness for the driver.
"""
from __future__ import annotations

import argparse
import collections
import errno
import itertools
import os
import queue
import select
import socket
import sys
import threading
import time
import tty
from pathlib import Path
from typing import Any

from .c863_model import C863Model, ClockLike, WallClock


# ------------------------------------------------------------------------------ faults
def garble(reply: bytes) -> bytes:
    """A corrupted copy of a reply: still one complete reply (ends in a bare LF, keeps the
    ``" \\n"`` continuations) but unparseable (escape byte in front, digits turned into
    letters, ``=`` into ``~``)."""
    body = reply[:-1] if reply.endswith(b"\n") else reply
    table = bytes.maketrans(b"0123456789=", b"GHIJKLMNOP~")
    body = body.translate(table).replace(b"\xb0", b"?").replace(b"\xb1", b"?")
    return b"\x1b" + body + b"\n"


FAULT_KINDS = ("drop", "garble", "delay")


# ------------------------------------------------------------------------------ the server
_instances = itertools.count()


def unique_serial_number() -> str:
    """A 10-digit serial number no other emulator alive on this machine has (process id and
    a counter): like real controllers, two emulators never share one, so a client that
    reconnects to a port name another emulator has taken over can tell (e.g. pty numbers
    freed by an unplug are reused by other processes at once)."""
    return f"{os.getpid() % 10**7:07d}{next(_instances) % 1000:03d}"


class C863Emulator:
    """The C-863 model served by a background thread on a pty or a loopback TCP socket.

    Args:
        clock: motion clock with ``now()`` (wall time by default; pass the rig's virtual
            clock to run in simulated time).
        link: optional path of a symlink to the pty (kept pointing at the current pty across
            :meth:`unplug`/:meth:`replug`, like a udev ``/dev/serial/by-id`` link).
        tcp: serve on a TCP socket on 127.0.0.1 instead of a pty (``port`` is then a
            pyserial ``socket://`` URL); ``tcp_port`` 0 picks a free port. One client at a
            time; a client that disconnects may connect again.
        axis_sign: the driver's ``axis_sign``; only used by :meth:`true_position`.
        **model_settings: passed to :class:`~sim_hardware.c863_model.C863Model` (travel,
            max_velocity, acceleration, resolution, address, ... in mm, mm/s, mm/s²);
            ``serial_number`` defaults to :func:`unique_serial_number`.

    Use ``with C863Emulator(...) as emu:`` or ``start()``/``stop()``; ``port`` is what a
    client opens.

    Virtual time: a command is executed at the clock time at which the serving thread reads
    it. A client must therefore wait for a reply before it advances a virtual clock (the
    real driver does: every state change is followed by ``ERR?``); a command sent without
    waiting may execute at a later virtual time.
    """

    def __init__(self, clock: ClockLike | None = None, *,
                 link: str | os.PathLike | None = None, tcp: bool = False,
                 tcp_port: int = 0, axis_sign: int = 1, **model_settings: Any) -> None:
        if axis_sign not in (1, -1):
            raise ValueError(f"axis_sign must be +1 or -1, got {axis_sign!r}")
        if tcp and link is not None:
            raise ValueError("a symlink only applies to a pty, not to a TCP socket")
        if not (isinstance(tcp_port, int) and 0 <= tcp_port <= 65535):
            raise ValueError(f"tcp_port must be 0 (any free port) .. 65535, got {tcp_port!r}")
        self.clock: ClockLike = clock if clock is not None else WallClock()
        model_settings.setdefault("serial_number", unique_serial_number())
        self.model = C863Model(self.clock, **model_settings)
        self.axis_sign = axis_sign
        self.link = Path(link) if link is not None else None
        self.tcp = bool(tcp)
        self._tcp_port = int(tcp_port)
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._pty_path: str | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._wake_r, self._wake_w = -1, -1
        self._requests: queue.Queue = queue.Queue()
        self._faults: list[list] = []  # [kind, remaining (None = forever), delay]
        self._fault_lock = threading.Lock()
        self._outq: collections.deque[tuple[float, bytes]] = collections.deque()
        self.rx_log = bytearray()  # last 64 KiB received (tests check e.g. that no CR is sent)
        self.stats = {"rx_bytes": 0, "replies": 0, "dropped": 0, "garbled": 0, "delayed": 0,
                      "lost_writes": 0, "eio": 0, "connections": 0}

    # ------------------------------------------------------------ life cycle
    def start(self) -> str:
        """Open the pty (or the TCP socket), start serving; returns ``port``."""
        if self._thread is not None:
            return self.port
        self._stopping.clear()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._open_link()
        self._thread = threading.Thread(target=self._serve, name="c863-emulator", daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        """Stop serving and close the link (and remove the symlink). Safe to call twice."""
        if self._thread is None:
            return
        self._stopping.set()
        self._wake()
        self._thread.join(timeout=5.0)
        self._thread = None
        self._close_link()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._wake_r = self._wake_w = -1

    def __enter__(self) -> "C863Emulator":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def port(self) -> str:
        """What a client opens: ``socket://127.0.0.1:PORT`` (TCP), else the symlink if one
        was given, else the pty (``/dev/pts/N``). RuntimeError before ``start``."""
        if self.tcp:
            if self._tcp_port == 0:
                raise RuntimeError("emulator not started")
            return f"socket://127.0.0.1:{self._tcp_port}"
        if self.link is not None:
            return str(self.link)
        if self._pty_path is None:
            raise RuntimeError("emulator not started (or unplugged)")
        return self._pty_path

    @property
    def pty_path(self) -> str | None:
        """The current pty slave path, None while unplugged or stopped (or serving TCP)."""
        return self._pty_path

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------ coupling and state
    def true_position(self, t: float | None = None) -> float:
        """Where the plate really is, in m, interface sign convention (axis_sign × physical
        mm / 1000; physical = controller frame once referenced), at clock time t (default
        now). Not quantised."""
        return self.axis_sign * self.model.physical_position(t) / 1000.0

    # ------------------------------------------------------------ fault switches
    def inject(self, kind: str, count: int | None = 1, delay: float = 0.0) -> None:
        """Arm a reply fault: ``"drop"`` (reply not sent; the command is still executed),
        ``"garble"`` (reply corrupted, see :func:`garble`) or ``"delay"`` (reply sent
        ``delay`` s of wall time late; later replies queue behind it). ``count`` replies are
        affected (None: all until :meth:`clear_faults`)."""
        if kind not in FAULT_KINDS:
            raise ValueError(f"fault kind must be one of {FAULT_KINDS}, got {kind!r}")
        if count is not None and count < 1:
            raise ValueError("count must be >= 1 or None")
        if kind == "delay" and not delay > 0:
            raise ValueError("a delay fault needs delay > 0 s")
        with self._fault_lock:
            self._faults.append([kind, count, float(delay)])

    def clear_faults(self) -> None:
        """Disarm every reply fault (replies already delayed are still sent)."""
        with self._fault_lock:
            self._faults.clear()

    def unplug(self) -> None:
        """'USB unplugged': close the pty (and remove the symlink) or the TCP socket; the
        client's reads/writes fail. The controller keeps its state, and a move in progress
        goes on to its target, until and after :meth:`replug`."""
        self._request("unplug")

    def replug(self) -> str:
        """'USB plugged in again': a new pty (new ``/dev/pts`` number; the symlink, if any,
        is moved to it) or the TCP socket listening again on the same port. Returns
        ``port``."""
        self._request("replug")
        return self.port

    def motion_error(self) -> None:
        """Servo trips off with error 1024 (as on a position error too large)."""
        self.model.inject_motion_error()

    def limit_switch(self) -> None:
        """The stage trips a limit switch now: motion stops, error 216, servo stays on."""
        self.model.inject_limit_switch()

    def schedule_fault(self, kind: str, at: float) -> None:
        """``"motion_error"`` or ``"limit_switch"`` happens at clock time ``at`` (s): the
        stage stops then, whatever the client asks meanwhile (the fault campaign's and the
        tests' controller faults at random times)."""
        self.model.schedule_fault(kind, at)

    # ------------------------------------------------------------ internals
    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def _request(self, action: str) -> None:
        if not self.running:
            raise RuntimeError("emulator not running")
        done = threading.Event()
        self._requests.put((action, done))
        self._wake()
        if not done.wait(5.0):  # pragma: no cover - serve thread stuck
            raise RuntimeError(f"emulator did not perform {action!r}")

    def _open_link(self) -> None:
        if self.tcp:
            listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listener.bind(("127.0.0.1", self._tcp_port))
            listener.listen(1)
            listener.setblocking(False)
            self._listener = listener
            self._tcp_port = listener.getsockname()[1]
        else:
            master, slave = os.openpty()
            tty.setraw(slave)  # at once: no echo, no CR/LF mapping
            os.set_blocking(master, False)
            self._master, self._slave = master, slave
            self._pty_path = os.ttyname(slave)
            if self.link is not None:
                tmp = self.link.with_name(self.link.name + ".tmp")
                try:
                    tmp.unlink()
                except FileNotFoundError:
                    pass
                os.symlink(self._pty_path, tmp)
                os.replace(tmp, self.link)
        self.model.reset_framing()

    def _close_link(self) -> None:
        for sock in (self._client, self._listener):
            if sock is not None:
                sock.close()
        self._client = self._listener = None
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
        self._pty_path = None
        self._outq.clear()
        if self.link is not None:  # as udev removes /dev/serial/by-id/... on unplug
            try:
                if self.link.is_symlink():
                    self.link.unlink()
            except OSError:
                pass

    def _plugged(self) -> bool:
        return self._master is not None or self._listener is not None

    def _handle_requests(self) -> None:
        while True:
            try:
                action, done = self._requests.get_nowait()
            except queue.Empty:
                return
            try:
                if action == "unplug":
                    self._close_link()
                elif action == "replug" and not self._plugged():
                    self._open_link()
            finally:
                done.set()

    def _send(self, reply: bytes, wall: float) -> None:
        delay = 0.0
        with self._fault_lock:
            if self._faults:
                fault = self._faults[0]
                kind = fault[0]
                if fault[1] is not None:
                    fault[1] -= 1
                    if fault[1] <= 0:
                        self._faults.pop(0)
                if kind == "drop":
                    self.stats["dropped"] += 1
                    return
                if kind == "garble":
                    self.stats["garbled"] += 1
                    reply = garble(reply)
                else:
                    self.stats["delayed"] += 1
                    delay = fault[2]
        due = wall + delay
        if self._outq:
            due = max(due, self._outq[-1][0])
        self._outq.append((due, reply))
        self._flush_out(wall)

    def _flush_out(self, wall: float) -> None:
        while self._outq and self._outq[0][0] <= wall:
            due, data = self._outq.popleft()
            rest = self._write(data)
            if rest:                     # the client reads slower than the reply comes
                self._outq.appendleft((due, rest))
                return

    def _write(self, data: bytes) -> bytes:
        """Write what the link takes now; returns the rest (b"" when all is written or
        lost). A long reply (``DRR?``: tens of kB) fills the pty buffer: the rest waits
        until the client has read (the serve loop waits for the link to be writable)."""
        try:
            if self._client is not None:
                n = self._client.send(data)
            elif self._master is not None:
                n = os.write(self._master, data)
            else:
                self.stats["lost_writes"] += 1
                return b""
        except BlockingIOError:
            return data
        except OSError:
            # the client side is gone: the bytes are lost, as on a serial line without a
            # listener
            self.stats["lost_writes"] += 1
            return b""
        if n == len(data):
            self.stats["replies"] += 1
        return data[n:]

    def _read_link(self, ready: list) -> bytes:
        """Accept a TCP client or read what arrived on the pty/socket (b"" if nothing)."""
        if self._listener is not None and self._listener in ready:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return b""
            if self._client is not None:
                self._client.close()  # one client at a time: the newest wins
            client.setblocking(False)
            self._client = client
            self.stats["connections"] += 1
            self.model.reset_framing()
            return b""
        if self._client is not None and self._client in ready:
            try:
                data = self._client.recv(4096)
            except BlockingIOError:
                return b""
            except OSError:
                data = b""
            if not data:  # the client closed the connection
                self._client.close()
                self._client = None
                self._outq.clear()
            return data
        master = self._master
        if master is not None and master in ready:
            try:
                return os.read(master, 4096)
            except BlockingIOError:
                return b""
            except OSError as exc:
                if exc.errno != errno.EIO:
                    raise
                # EIO: no slave open (client gone); we keep one open, so rare. Keep serving.
                self.stats["eio"] += 1
                self._stopping.wait(0.01)
        return b""

    def _serve(self) -> None:
        while not self._stopping.is_set():
            wall = time.monotonic()
            timeout = 0.05
            pending = self.model.partial_deadline()
            if pending is not None:
                timeout = min(timeout, max(0.0, pending - wall) + 1e-3)
            if self._outq and self._outq[0][0] > wall:    # a delayed reply
                timeout = min(timeout, self._outq[0][0] - wall)
            fds: list = [self._wake_r]
            fds += [x for x in (self._master, self._listener, self._client) if x is not None]
            link = self._client if self._client is not None else self._master
            # a reply that is due but did not fit: wait until the link takes more
            waiting = [link] if link is not None and self._outq and \
                self._outq[0][0] <= wall else []
            try:
                ready, _, _ = select.select(fds, waiting, [], timeout)
            except (OSError, ValueError):  # fd closed under us (should not happen)
                ready = []
            if self._wake_r in ready:
                try:
                    os.read(self._wake_r, 4096)
                except OSError:
                    pass
                self._handle_requests()
                continue
            data = self._read_link(ready)
            if data:
                now = time.monotonic()
                self.stats["rx_bytes"] += len(data)
                self.rx_log += data
                if len(self.rx_log) > 65536:
                    del self.rx_log[:-65536]
                for reply in self.model.feed(data, now):
                    self._send(reply, now)
            now = time.monotonic()
            self.model.poll(now)
            self._flush_out(now)


# ------------------------------------------------------------------------------ command line
_CONSOLE_HELP = """fault switches (type a line, then Enter):
  drop [N]          drop the next N replies (default 1; 'all' = until clear)
  garble [N]        garble the next N replies
  delay S [N]       delay the next N replies by S seconds
  clear             disarm all faults
  unplug / replug   close the port / open a new one (the --link follows)
  motion-error      trip the servo with error 1024
  limit-switch      trip a limit switch (error 216, motion stops)
  status            print position, servo, referenced, error
  quit              stop the emulator"""


def _console(emu: C863Emulator, stream: Any) -> bool:
    """Read fault-switch commands from ``stream``; returns True on 'quit', False on EOF."""
    for raw in stream:
        words = raw.split()
        if not words:
            continue
        cmd, rest = words[0].lower(), words[1:]
        try:
            if cmd in ("drop", "garble"):
                n = None if rest and rest[0] == "all" else int(rest[0]) if rest else 1
                emu.inject(cmd, n)
            elif cmd == "delay":
                n = None if len(rest) > 1 and rest[1] == "all" else int(rest[1]) if len(
                    rest) > 1 else 1
                emu.inject("delay", n, float(rest[0]))
            elif cmd == "clear":
                emu.clear_faults()
            elif cmd == "unplug":
                emu.unplug()
            elif cmd == "replug":
                print(emu.replug(), flush=True)
            elif cmd == "motion-error":
                emu.motion_error()
            elif cmd == "limit-switch":
                emu.limit_switch()
            elif cmd == "status":
                m = emu.model
                print(f"position {m.physical_position():.6f} mm, servo {int(m.servo)}, "
                      f"referenced {int(m.referenced)}, error {m.error}, port {emu.port}",
                      flush=True)
            elif cmd in ("quit", "exit"):
                return True
            else:
                print(_CONSOLE_HELP, flush=True)
        except (ValueError, IndexError, RuntimeError) as exc:
            print(f"error: {exc}", flush=True)
    return False


def main(argv: list[str] | None = None) -> int:
    """``softrig emulate c863``: start the emulator, print the port a client opens (first
    line of stdout: a pty path or a ``socket://`` URL), serve until Ctrl-C (or 'quit' on
    stdin). Returns the exit status (0)."""
    p = argparse.ArgumentParser(prog="softrig emulate c863",
                                description="PI C-863 + M-451 GCS 2.0 emulator on a "
                                            "pseudo-terminal or a loopback TCP port (units mm, "
                                            "mm/s, mm/s^2)")
    p.add_argument("--travel", nargs=2, type=float, default=(0.0, 50.0), metavar=("MIN", "MAX"),
                   help="travel limits in mm (default 0 50; M-451 range unconfirmed)")
    p.add_argument("--max-velocity", type=float, default=10.0, help="mm/s (default 10)")
    p.add_argument("--acceleration", type=float, default=20.0, help="mm/s^2 (default 20)")
    p.add_argument("--resolution", type=float, default=1e-4, help="POS? quantisation in mm")
    p.add_argument("--address", type=int, default=1, help="daisy-chain device number 1-16")
    p.add_argument("--initial-position", type=float, default=None, help="mm at power-on")
    p.add_argument("--reference-position", type=float, default=None,
                   help="reference switch in mm (default mid travel)")
    p.add_argument("--referenced", action="store_true",
                   help="start referenced with servo on (skip the reference move)")
    p.add_argument("--line-timeout", type=float, default=0.5,
                   help="s before a partial line latches error 307")
    p.add_argument("--nul-prefix", action="store_true",
                   help="start multi-line replies with a NUL byte, like some real units")
    p.add_argument("--servo-bandwidth", type=float, default=None, metavar="HZ",
                   help="closed-loop bandwidth of the emulated servo (a following error the "
                        "data recorder records); default: the stage follows the profile")
    p.add_argument("--link", default=None, help="also create this symlink to the pty")
    p.add_argument("--tcp", type=int, default=None, metavar="PORT",
                   help="serve on 127.0.0.1:PORT instead of a pty (0: a free port); clients "
                        "open socket://127.0.0.1:PORT")
    p.add_argument("--serial-number", default=None,
                   help="serial number in *IDN? (default: one no other emulator has)")
    args = p.parse_args(argv)
    try:
        emu = C863Emulator(link=args.link, tcp=args.tcp is not None, tcp_port=args.tcp or 0,
                           serial_number=args.serial_number or unique_serial_number(),
                           travel=tuple(args.travel),
                           max_velocity=args.max_velocity, acceleration=args.acceleration,
                           resolution=args.resolution, address=args.address,
                           initial_position=args.initial_position,
                           reference_position=args.reference_position,
                           referenced=args.referenced, servo=args.referenced,
                           line_timeout=args.line_timeout, nul_prefix=args.nul_prefix,
                           servo_bandwidth=args.servo_bandwidth)
    except ValueError as exc:
        p.error(str(exc))
    print(emu.start(), flush=True)
    print("C-863 emulator serving; Ctrl-C to stop. Type 'help' for fault switches.",
          file=sys.stderr, flush=True)
    try:
        if not _console(emu, sys.stdin):
            while True:
                time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        emu.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
