"""``unix:///path/to/socket``: a serial port carried by a Unix stream socket.

pyserial's own ``socket://`` handler speaks TCP; this one reuses it for ``AF_UNIX``, so a
process on the same host (the simulated controller, :mod:`omniball.drivers.sim.socket_link`) serves
the same byte stream a USB-serial device would, reachable only through the file system's
permissions and without the tty layer's kernel worker in the path. Baud rate and the other
line settings are accepted and ignored, as by ``socket://``; the far end paces the bytes.
"""

from __future__ import annotations

import fcntl
import socket
import struct
import termios
from typing import Any

from serial import SerialException
from serial.urlhandler import protocol_socket

_SCHEME = "unix://"


def socket_path_from_url(url: str) -> str:
    """The absolute socket path of ``unix:///abs/path``; SerialException if it is not one."""
    if not url.lower().startswith(_SCHEME):
        raise SerialException(f"expected unix:///<absolute socket path>, got {url!r}")
    path = url[len(_SCHEME):]
    if not path.startswith("/") or "\0" in path:
        raise SerialException(f"{url!r}: the socket path must be absolute (unix:///<path>)")
    return path


class Serial(protocol_socket.Serial):  # type: ignore[misc]  # pyserial is untyped
    """pyserial's socket port, connected to a Unix socket instead of a TCP address."""

    _socket: socket.socket | None
    is_open: bool

    def open(self) -> None:
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        if self.is_open:
            raise SerialException("Port is already open.")
        path = socket_path_from_url(str(self.portstr))
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.settimeout(protocol_socket.POLL_TIMEOUT)
            sock.connect(path)
        except OSError as exc:
            sock.close()
            raise SerialException(f"could not open port {self.portstr}: {exc}") from exc
        sock.setblocking(False)
        self.logger = None
        self._socket = sock
        self.is_open = True
        self.reset_input_buffer()
        self.reset_output_buffer()

    def from_url(self, url: str) -> Any:
        return socket_path_from_url(url)

    @property
    def in_waiting(self) -> int:
        """Bytes readable now (FIONREAD; pyserial's socket port says only 0 or 1)."""
        sock = self._socket
        if not self.is_open or sock is None:
            raise protocol_socket.PortNotOpenError()
        raw = fcntl.ioctl(sock.fileno(), termios.FIONREAD, b"\0\0\0\0")
        return int(struct.unpack("i", raw)[0])

    def close(self) -> None:
        # pyserial's socket port sleeps 0.3 s here for TCP servers that need time to re-listen;
        # a Unix listener needs none, and a reconnect must not wait for it.
        if self.is_open:
            sock: socket.socket | None = self._socket
            self._socket = None
            if sock is not None:
                try:
                    sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                sock.close()
            self.is_open = False
