"""Zenoh session configuration shared by `tail-serve`, its clients and the bench.

Default: peer mode on loopback with multicast scouting and gossip off, so nothing leaves
the machine and nothing is found by accident. The server listens on
``tcp/127.0.0.1:<port>``; clients connect to it and to nothing else: with gossip on, a peer
that dialed the server was announced to the clients, which then connected to it and took
its fake replica token for a real one. A ``--zenoh-config FILE`` (json5, Zenoh's own format) replaces the default
entirely and is how routers, TLS and access control are switched on (docs/SERVING.md, "Serving and
running across machines"; docs/SERVING_SECURITY.md).
"""
from __future__ import annotations

import json
import re
import socket
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_PORT = 7447


class ZenohConfigError(ValueError):
    """A configuration that cannot be used; str(err) is one line."""


@dataclass
class ZenohSettings:
    mode: str = "peer"                                   # "peer" | "client" | "router"
    listen: list[str] = field(default_factory=list)      # e.g. ["tcp/127.0.0.1:7447"]
    connect: list[str] = field(default_factory=list)
    config_file: str | None = None                       # json5 file; overrides everything above

    def __post_init__(self):
        if self.mode not in ("peer", "client", "router"):
            raise ZenohConfigError(f"zenoh mode {self.mode!r} must be peer, client or router")
        for endpoint in self.listen + self.connect:
            if "/" not in endpoint:
                raise ZenohConfigError(f"zenoh endpoint {endpoint!r} must look like tcp/127.0.0.1:7447")


def loopback(port: int = DEFAULT_PORT) -> str:
    return f"tcp/127.0.0.1:{port}"


def server_settings(port: int = DEFAULT_PORT, connect: list[str] | None = None,
                    config_file: str | None = None) -> ZenohSettings:
    return ZenohSettings(mode="peer", listen=[loopback(port)], connect=list(connect or []),
                         config_file=config_file)


def client_settings(endpoints: list[str] | None = None, config_file: str | None = None) -> ZenohSettings:
    # A client peer does not listen: it only dials the server(s) or router it is given.
    return ZenohSettings(mode="peer", listen=[], connect=list(endpoints or [loopback()]),
                         config_file=config_file)


def to_json5(settings: ZenohSettings) -> str:
    """The json5 text Zenoh receives for a settings object without a config file."""
    doc = {
        "mode": settings.mode,
        "listen": {"endpoints": settings.listen},
        "connect": {"endpoints": settings.connect},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    return json.dumps(doc)


def make_config(settings: ZenohSettings):
    """A zenoh.Config; raises ZenohConfigError with a one-line reason."""
    import zenoh

    if settings.config_file:
        path = Path(settings.config_file)
        if not path.is_file():
            raise ZenohConfigError(f"zenoh config file {path} does not exist")
        try:
            return zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises ZError with a multi-line text
            raise ZenohConfigError(f"zenoh config file {path} is invalid: {_one_line(exc)}") from None
    try:
        return zenoh.Config.from_json5(to_json5(settings))
    except Exception as exc:
        raise ZenohConfigError(f"zenoh config rejected: {_one_line(exc)}") from None


def open_session(settings: ZenohSettings):
    """Open a Zenoh session, turning a failure (e.g. port already taken) into ZenohConfigError."""
    import zenoh

    config = make_config(settings)
    try:
        return zenoh.open(config)
    except Exception as exc:
        where = ", ".join(settings.listen) or settings.config_file or "the configured endpoints"
        raise ZenohConfigError(f"cannot open a Zenoh session on {where}: {_one_line(exc)}") from None


def port_is_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    text = re.sub(r" at /\S+", "", text)  # drop Rust source locations
    return text[:300] or type(exc).__name__
