"""Zenoh session configuration shared by `tail-serve`, its clients and the bench.

Default: peer mode on a Unix socket, ``unixsock-stream/<run dir>/<port>.sock``, with
multicast scouting and gossip off. The run directory (``$XDG_RUNTIME_DIR/tail``, else
``~/.cache/tail/run``) is the user's own and mode 0700, so the kernel refuses every other
user's process a connection, and the socket's path while tail-serve is down: on
``tcp/127.0.0.1`` any local process could dial the server in client mode and declare a
replica that the server routed to every client, or bind the port first. ``<port>`` is only
the socket's name (``--port``, 7447 by default), so several servers can run side by side.
Clients connect to the server and to nothing else: with gossip on, a peer that dialed the
server was announced to the clients, which then connected to it. A ``--zenoh-config FILE``
(json5, Zenoh's own format) replaces the default entirely and is how TCP, routers, TLS and
access control are switched on (docs/SERVING.md, "Serving and running across machines";
docs/SERVING_SECURITY.md).
"""
from __future__ import annotations

import json
import os
import re
import socket
import stat
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_PORT = 7447


class ZenohConfigError(ValueError):
    """A configuration that cannot be used; str(err) is one line."""


@dataclass
class ZenohSettings:
    mode: str = "peer"                                   # "peer" | "client" | "router"
    listen: list[str] = field(default_factory=list)      # e.g. [local_endpoint(7447)], ["tcp/0.0.0.0:7447"]
    connect: list[str] = field(default_factory=list)
    config_file: str | None = None                       # json5 file; overrides everything above

    def __post_init__(self):
        if self.mode not in ("peer", "client", "router"):
            raise ZenohConfigError(f"zenoh mode {self.mode!r} must be peer, client or router")
        for endpoint in self.listen + self.connect:
            if "/" not in endpoint:
                raise ZenohConfigError(f"zenoh endpoint {endpoint!r} must look like tcp/127.0.0.1:7447")


UNIX = "unixsock-stream/"
_SUN_PATH_MAX = 107   # bytes of a Unix socket's path, Linux's sockaddr_un less its NUL


def run_dir() -> Path:
    """The folder of the local sockets: the user's runtime folder when the session has one
    (its own, mode 0700, on tmpfs), else one under the home folder; never a shared one
    such as /tmp, where another user could create it first."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    return Path(runtime) / "tail" if runtime else Path.home() / ".cache" / "tail" / "run"


def local_endpoint(port: int = DEFAULT_PORT) -> str:
    """The endpoint of the tail-serve (or tail-router) started with this --port on this machine."""
    return f"{UNIX}{run_dir() / f'{port}.sock'}"


def socket_path(endpoint: str) -> Path | None:
    """The socket file of a unixsock-stream endpoint; None for any other kind."""
    return Path(endpoint[len(UNIX):].split("#")[0].split("?")[0]) if endpoint.startswith(UNIX) else None


def owner_only_dir(folder: Path, listening: bool) -> None:
    """Raise ZenohConfigError unless only this user can put a socket in `folder`: a real
    folder (not a link) of this user's, or to dial, of root's, that no one else may write.
    To listen, the folder is created 0700, or tightened to 0700, so that no other user can
    dial the socket either; to dial, a folder that does not exist yet is left to Zenoh (a
    peer keeps dialing until the server creates it)."""
    if listening:
        try:
            folder.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as exc:
            raise ZenohConfigError(f"cannot create the socket folder {folder}: {exc.strerror}") from None
    try:
        st = os.lstat(folder)
    except FileNotFoundError:
        return
    owners = (os.geteuid(),) if listening else (os.geteuid(), 0)
    if not stat.S_ISDIR(st.st_mode) or st.st_uid not in owners or (not listening and st.st_mode & 0o022):
        raise ZenohConfigError(f"socket folder {folder} is not a folder of this user's (uid {os.geteuid()}) alone: "
                               f"remove it, or set XDG_RUNTIME_DIR to a folder of your own")
    if listening and st.st_mode & 0o077:
        os.chmod(folder, 0o700)


def server_settings(port: int = DEFAULT_PORT, connect: list[str] | None = None,
                    config_file: str | None = None) -> ZenohSettings:
    return ZenohSettings(mode="peer", listen=[local_endpoint(port)], connect=list(connect or []),
                         config_file=config_file)


def client_settings(endpoints: list[str] | None = None, config_file: str | None = None) -> ZenohSettings:
    # A client peer does not listen: it only dials the server(s) or router it is given.
    return ZenohSettings(mode="peer", listen=[], connect=list(endpoints or [local_endpoint()]),
                         config_file=config_file)


def check_sockets(listen: list[str], connect: list[str]) -> None:
    """The folders of the Unix-socket endpoints are this user's alone (created for the
    listening ones), and each path fits a socket address; raises ZenohConfigError."""
    for endpoint, listening in [(e, True) for e in listen] + [(e, False) for e in connect]:
        path = socket_path(endpoint)
        if path is None:
            continue
        if len(os.fsencode(path)) > _SUN_PATH_MAX:
            raise ZenohConfigError(f"socket path {path} is longer than {_SUN_PATH_MAX} bytes: "
                                   f"set XDG_RUNTIME_DIR to a shorter folder of your own")
        owner_only_dir(path.parent, listening)


def socket_in_use(path: Path) -> bool:
    """Something accepts connections on the Unix socket `path` (a file left by a server that
    was killed accepts none, and Zenoh replaces it)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        try:
            sock.connect(str(path))
        except OSError:
            return False
    return True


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
    """Open a Zenoh session, turning a failure (e.g. socket already taken) into ZenohConfigError."""
    import zenoh

    config = make_config(settings)
    if not settings.config_file:
        check_sockets(settings.listen, settings.connect)
    try:
        return zenoh.open(config)
    except Exception as exc:
        where = ", ".join(settings.listen) or settings.config_file or "the configured endpoints"
        raise ZenohConfigError(f"cannot open a Zenoh session on {where}: {_one_line(exc)}") from None


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    text = re.sub(r" at /\S+", "", text)  # drop Rust source locations
    return text[:300] or type(exc).__name__
