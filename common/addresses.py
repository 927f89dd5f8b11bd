"""Network addresses: Zenoh endpoints, rerun server URLs, and probing ports and hosts.

A leaf module, so the wire protocol, the dashboard and the launcher all take their addresses from one place.
"""

from __future__ import annotations

import ipaddress
import socket

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
# where `usfnav relay` listens for its host's actors: the next port, so a learner and a relay can share a host
RELAY_ENDPOINT = "tcp/127.0.0.1:7448"


def check_endpoint(endpoint: str) -> str:
    """`endpoint` when it has Zenoh's PROTOCOL/ADDRESS form, else a ValueError that shows the form."""
    if "/" not in endpoint or not endpoint.split("/", 1)[1]:
        raise ValueError(f"endpoint {endpoint!r}: expected PROTOCOL/ADDRESS:PORT such as {DEFAULT_ENDPOINT}")
    return endpoint


def endpoint_host(endpoint: str) -> str:
    """The host of a Zenoh endpoint: tcp/127.0.0.1:7447 -> 127.0.0.1, tcp/[::1]:7447 -> ::1."""
    return check_endpoint(endpoint).split("/", 1)[1].rsplit(":", 1)[0].strip("[]")


def endpoint_port(endpoint: str) -> int | None:
    """The port of a Zenoh endpoint (tls/10.0.0.1:7447 -> 7447), None for one without (a Unix socket)."""
    port = check_endpoint(endpoint).split("/", 1)[1].split("#", 1)[0].rsplit(":", 1)[-1]
    return int(port) if port.isdigit() else None


def endpoint_interface(endpoint: str) -> str:
    """The IP address a Zenoh endpoint such as tcp/127.0.0.1:7447 listens on: the dashboard's too."""
    host = endpoint_host(endpoint)
    return socket.gethostbyname(host) if host and ":" not in host and not host.replace(".", "").isdigit() else host


def encrypted(endpoint: str) -> bool:
    """Whether Zenoh encrypts what goes over this endpoint (TLS, and QUIC, which is TLS inside)."""
    return endpoint.startswith(("tls/", "quic/"))


def plaintext_beyond_loopback(endpoints: list[str] | tuple[str, ...]) -> list[str]:
    """The endpoints that would carry unencrypted traffic off this machine: not tls/ or quic/, and not on a
    loopback address (0.0.0.0 listens on every interface, so it counts)."""
    return [e for e in endpoints if not encrypted(e) and not ipaddress.ip_address(endpoint_interface(e)).is_loopback]


def free_endpoint(host: str = "127.0.0.1") -> str:
    """A TCP endpoint on `host` at a port that was free a moment ago."""
    with socket.socket() as probe:
        probe.bind((host, 0))
        return f"tcp/{host}:{probe.getsockname()[1]}"


def grpc_url(host: str, port: int) -> str:
    """The URL of a rerun gRPC server."""
    return f"rerun+http://{f'[{host}]' if ':' in host else host}:{port}/proxy"


def url_address(url: str) -> tuple[str, int]:
    """(host, port) of a rerun+http://HOST:PORT/proxy URL."""
    rest = url.split("://", 1)[-1].split("/", 1)[0]
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"rerun URL {url!r}: expected rerun+http://HOST:PORT/proxy")
    return host.strip("[]"), int(port)


def reachable(host: str, port: int, seconds: float = 1.0) -> bool:
    try:
        with socket.create_connection((host, port), timeout=seconds):
            return True
    except OSError:
        return False


def port_or_free(host: str, port: int) -> int:
    """`port` when it can be bound on `host`, else a free one (0 asks for a free one). rerun's server sink
    does not report a taken port, so it is probed here first."""
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
        try:
            probe.bind((host, port))
        except OSError:
            probe.bind((host, 0))
        return probe.getsockname()[1]
