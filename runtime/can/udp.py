"""Opening a motor map's bus, with python-can's ``udp_multicast`` kept on this machine.

``udp_multicast`` carries CAN frames between processes as UDP datagrams to a multicast group (the
bus's channel, e.g. ``239.255.1.2``); it is what lets the simulated actuators run in a process of
their own where no kernel CAN bus (vcan) exists. Three settings keep it to one machine, one bus
and one direction per socket:

- ``hop_limit`` defaults to 0 (IPv4 TTL 0 / IPv6 hop limit 0): the kernel loops the datagrams back
  to this host's sockets and never transmits them (a bus option in the map overrides it).
- On Linux the socket receives only the groups it joined itself (``IP_MULTICAST_ALL`` off): by
  default a socket bound to the port gets every group any socket on the host joined there, so two
  buses (or two runs) on one port would hear each other's frames.
- A port per direction: the motors listen on the bus's ``port`` (python-can's default 43113) and
  answer to ``port + 1``, where the controller listens. The kernel's multicast loop-back delivers a
  datagram to every member socket of the host, the sender's own included: on one port each side
  would receive (and unpack, and drop) every frame it sent, as many again as it needs. A python-can
  tool listening on ``port`` sees the commands; one on ``port + 1`` the replies.
"""

from __future__ import annotations

import ipaddress
import socket
import sys
from typing import Any

import can

from .motor_map import BusConfig

__all__ = ["CONTROLLER", "LOOPBACK_HOP_LIMIT", "MOTORS", "UDP_MULTICAST", "open_bus"]

UDP_MULTICAST = "udp_multicast"
#: the two ends of a bus: who listens on which port of a udp_multicast bus
CONTROLLER, MOTORS = "controller", "motors"
#: python-can's udp_multicast default port
DEFAULT_PORT = 43113
#: multicast datagrams with this TTL / hop limit never leave the host
LOOPBACK_HOP_LIMIT = 0
#: Linux ``IP_MULTICAST_ALL`` (socket.h; the socket module of Python 3.11 does not name it)
_IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)
_IPV6_MULTICAST_ALL = getattr(socket, "IPV6_MULTICAST_ALL", 29)


def open_bus(config: BusConfig, side: str = CONTROLLER) -> can.BusABC:
    """``can.Bus(**config.bus_kwargs())``; on ``udp_multicast`` host-local (TTL 0), deaf to other groups,
    and ``side`` (CONTROLLER or MOTORS) listening on its own port (module doc)."""
    if side not in (CONTROLLER, MOTORS):
        raise ValueError(f"side must be {CONTROLLER!r} or {MOTORS!r}, got {side!r}")
    kwargs: dict[str, Any] = config.bus_kwargs()
    if config.interface != UDP_MULTICAST:
        return can.Bus(**kwargs)
    try:
        group = ipaddress.ip_address(str(config.channel))
    except ValueError:
        group = None
    if group is None or not group.is_multicast:
        raise can.CanInitializationError(f"{config.channel!r} is not a multicast group address (IPv4 in "
                                         "224.0.0.0/4, e.g. 239.255.0.1; IPv6 in ff00::/8)")
    kwargs.setdefault("hop_limit", LOOPBACK_HOP_LIMIT)
    kwargs.pop("bitrate", None)  # a UDP group has no bit rate (the bus-load check still uses the map's)
    kwargs.pop("data_bitrate", None)
    port = int(kwargs.pop("port", DEFAULT_PORT))
    rx, tx = (port + 1, port) if side == CONTROLLER else (port, port + 1)
    bus = can.Bus(port=rx, **kwargs)
    mc = getattr(bus, "_multicast", None)
    sock = getattr(mc, "_socket", None)
    if not isinstance(getattr(mc, "_send_destination", None), tuple):
        bus.shutdown()  # python-can's UdpMulticastBus laid out otherwise: cannot send to the other port
        raise can.CanInitializationError("this python-can's udp_multicast bus cannot send to a port other than "
                                         "its own")
    mc._send_destination = (mc._send_destination[0], tx, *mc._send_destination[2:])  # type: ignore[union-attr]
    if sys.platform.startswith("linux") and isinstance(sock, socket.socket):
        try:
            if sock.family == socket.AF_INET6:
                sock.setsockopt(socket.IPPROTO_IPV6, _IPV6_MULTICAST_ALL, 0)
            else:
                sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
        except OSError as exc:
            bus.shutdown()
            raise can.CanInitializationError(f"cannot restrict the socket to its group: {exc}") from None
    return bus
