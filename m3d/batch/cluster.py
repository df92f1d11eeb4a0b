"""The Ray cluster `m3d batch --ray ADDRESS` runs on: its address checked as it is given, and
the cluster asked to answer before Ray is, since Ray's own connection waits for minutes (or for
ever, when something else listens there) and fills stderr meanwhile.

ADDRESS is HOST:PORT (a head node's GCS, `ray start --head` prints it), ray://HOST:PORT (a Ray
Client server) or `auto` (the cluster `ray start` left on this machine, or $RAY_ADDRESS). Ray's
GCS and its client server speak gRPC, that is HTTP/2: the check opens a TCP connection and
waits for the HTTP/2 settings frame that such a server sends first, within `RAY_CONNECT_S`.
"""

import os
import socket
from urllib.parse import urlsplit

from m3d.errors import InputError, quoted

HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"
SETTINGS_FRAME = b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"  # empty, type 4, stream 0
HINT = "start one with `ray start --head`, or give the address it printed"


def parse_address(address: str) -> tuple[str, int] | None:
    """(host, port) of HOST:PORT or ray://HOST:PORT, None for `auto`; an InputError for any
    other text."""
    if address == "auto":
        return None
    text = address[len("ray://") :] if address.startswith("ray://") else address
    bad = InputError(
        f"--ray {quoted(address)}: not a Ray address; give HOST:PORT (as 10.0.0.1:6379), "
        "ray://HOST:PORT, auto, or --ray alone for a Ray on this machine"
    )
    if not text or any(c.isspace() or c in "/?#@" for c in text):
        raise bad
    try:
        parts = urlsplit(f"//{text}")
        host, port = parts.hostname, parts.port
    except ValueError:
        raise bad from None
    if not host or port is None or not 0 < port < 65536:
        raise bad
    return host, port


def check_reachable(address: str, timeout: float) -> None:
    """Raise an InputError unless a gRPC server answers at `address` within `timeout` seconds
    (with Ray's TLS on, a TCP connection is all that is checked)."""
    where = parse_address(address)
    if where is None:
        return
    host, port = where
    try:
        with socket.create_connection((host, port), timeout=timeout) as connection:
            if os.environ.get("RAY_USE_TLS", "0").lower() in ("1", "true"):
                return
            connection.settimeout(timeout)
            connection.sendall(HTTP2_PREFACE + SETTINGS_FRAME)
            first = _read(connection, len(SETTINGS_FRAME))
    except TimeoutError:
        raise InputError(
            f"--ray {address}: no Ray cluster answered within {timeout:g} s; {HINT}"
        ) from None
    except OSError as error:
        reason = error.strerror or str(error)
        raise InputError(f"--ray {address}: cannot connect ({reason}); {HINT}") from None
    if len(first) < len(SETTINGS_FRAME) or first[3] != SETTINGS_FRAME[3]:
        raise InputError(f"--ray {address}: what listens there is not a Ray cluster; {HINT}")


def _read(connection: socket.socket, count: int) -> bytes:
    data = b""
    while len(data) < count:
        chunk = connection.recv(count - len(data))
        if not chunk:
            break
        data += chunk
    return data
