"""The one place sockets of ours are created and bound: the HTTP listening socket
(`service.server`) and the port reservation of `serve --workers` (`service.workers`)."""

from __future__ import annotations

import socket


def bound_socket(host: str, port: int, *, reuse_port: bool, what: str) -> socket.socket:
    """A TCP socket bound to host:port (IPv6 when host has a colon), SO_REUSEADDR always and
    SO_REUSEPORT when asked; OSError naming `what` and the address when the bind fails."""
    sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    if reuse_port:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise OSError(f"cannot bind {what}{host}:{port}: {exc}") from None
    return sock
