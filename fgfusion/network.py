"""Whether an address is this machine only: the one loopback check (the viewer's ``--bind``, the
Dask scheduler's address, the spawned viewer's port)."""

from __future__ import annotations

import ipaddress
import socket

__all__ = ["is_loopback"]


def is_loopback(address: str) -> bool:
    """True when ``address`` names this machine's loopback interface only: a host (an IP, a name),
    with or without a port and a scheme (``tcp://host:port``, ``host:port``, ``[::1]:port``,
    ``inproc://...``). A loopback IP (127.0.0.0/8, ::1), ``localhost``, or a name that resolves
    only to loopback addresses is; an unresolvable name, an empty host (a bind to every interface)
    and ``0.0.0.0`` / ``::`` are not."""
    rest = address.strip()
    if "://" in rest:
        scheme, rest = rest.split("://", 1)
        if scheme == "inproc":
            return True
    host = rest
    if host.startswith("["):  # [IPv6]:port
        host = host[1:].split("]", 1)[0]
    elif host.count(":") == 1:  # host:port (a bare IPv6 address has two or more)
        host = host.rsplit(":", 1)[0]
    host = host.strip()
    if not host:
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0].split("%")[0]).is_loopback for i in infos)
