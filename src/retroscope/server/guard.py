"""Request hardening in front of every route: no request can wedge the server or act for a foreign page.

One ASGI middleware (`RequestGuard`, hooked by `create_app` with one line) checks, before a route runs:

- **Body size**: beyond `MAX_BODY_BYTES` (1 MB; a route that needs more is listed in `BODY_LIMITS`) the answer
  is 413 at once, from the `Content-Length` header, or while a chunked body streams in (a 200 MB body took
  329 s to reject).
- **Host and Origin** (DNS rebinding, cross-site requests): on every state-changing request (POST, PUT, PATCH,
  DELETE) and on the WebSocket, the `Host` name must be one of the server's own (loopback names, the bound
  address, this machine's names, an IP address) or a name the operator configured (`retroscope serve
  --allow-host NAME`, or `RETROSCOPE_ALLOWED_HOSTS=a,b`); an `Origin`, when sent, must name one of them too.
  The emergency stop is exempt: stopping is always allowed.
- **Tokens and queries**: a credential (Authorization header, token cookie or query) that is not ASCII is a 400
  (it was a 500, unauthenticated); a query string beyond `MAX_QUERY_BYTES` is a 414.

`param_path_error` is the job-params rule beside it: paths in params are relative to the data dir (or inside it).
"""

from __future__ import annotations

import ipaddress
import json
import os
import socket
from pathlib import Path, PurePosixPath
from typing import Any, Iterable
from urllib.parse import urlsplit

MAX_BODY_BYTES = 1_000_000
BODY_LIMITS: dict[str, int] = {}  # path prefix → bytes, for a route that needs more than MAX_BODY_BYTES
MAX_QUERY_BYTES = 16_384
STATE_CHANGING = {"POST", "PUT", "PATCH", "DELETE"}
ALWAYS_ALLOWED = ("/api/v1/stage/stop",)  # safety: any client may stop the stage
ALLOWED_HOSTS_ENV = "RETROSCOPE_ALLOWED_HOSTS"
CREDENTIAL_NAMES = ("authorization", "cookie")


def _ip(text: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        return ipaddress.ip_address(text.strip("[]").split("%", 1)[0])
    except ValueError:
        return None


def resolved_addresses(host: str) -> list[str]:
    """Every address `host` resolves to ("" and "0.0.0.0": all interfaces)."""
    try:
        return sorted({i[4][0] for i in socket.getaddrinfo(host or None, None, proto=socket.IPPROTO_TCP)})
    except (socket.gaierror, UnicodeError, OSError):
        return []


def is_loopback_bind(host: str) -> bool:
    """Loopback trust is decided by the addresses the server actually binds: `host` resolved, all loopback
    (`127.lab.example` resolving to a LAN address is not loopback, whatever its name says)."""
    if host in ("", "0.0.0.0", "::"):
        return False
    addrs = resolved_addresses(host)
    return bool(addrs) and all((ip := _ip(a)) is not None and ip.is_loopback for a in addrs)


def _local_addresses() -> set[str]:
    out = {"127.0.0.1", "::1"}
    for name in {socket.gethostname(), socket.getfqdn()}:
        out.update(resolved_addresses(name))
    try:  # the address of the interface towards a LAN (no packet is sent)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))
            out.add(s.getsockname()[0])
    except OSError:
        pass
    return out


def configured_hosts(extra: Iterable[str] = ()) -> set[str]:
    names = {n.strip().lower() for n in os.environ.get(ALLOWED_HOSTS_ENV, "").split(",") if n.strip()}
    return names | {n.strip().lower() for n in extra if n and n.strip()}


class HostPolicy:
    """Which names this server answers to, for Host and Origin checks."""

    def __init__(self, bound_host: str, extra: Iterable[str] = ()) -> None:
        hostname = socket.gethostname().lower()
        self.names = {"localhost", hostname, f"{hostname}.local", socket.getfqdn().lower()} | configured_hosts(extra)
        if bound_host and _ip(bound_host) is None and bound_host not in ("0.0.0.0", "::"):
            self.names.add(bound_host.lower())
        self.addresses = _local_addresses() | set(resolved_addresses(bound_host)) if bound_host else _local_addresses()

    def host_allowed(self, hostname: str) -> bool:
        """A Host header's name: ours, or any IP address (an IP cannot be re-bound by DNS)."""
        name = hostname.lower().rstrip(".")
        return _ip(name) is not None or name in self.names

    def origin_allowed(self, origin: str) -> bool:
        """An Origin: a page served by one of our names or addresses (never another machine's page)."""
        if origin == "null":
            return False
        parts = urlsplit(origin)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            return False
        name = parts.hostname.lower().rstrip(".")
        ip = _ip(name)
        if ip is not None:
            return ip.is_loopback or str(ip) in self.addresses
        return name in self.names

    def describe(self) -> str:
        return ", ".join(sorted(self.names)) + " or an IP address"


def _host_name(host_header: str) -> str:
    if host_header.startswith("["):  # [::1]:8000
        return host_header[1:host_header.find("]")] if "]" in host_header else host_header
    return host_header.rsplit(":", 1)[0] if host_header.count(":") == 1 else host_header


def _headers(scope) -> dict[str, str]:
    return {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}


def _non_ascii_credential(headers: dict[str, str], query: bytes) -> str | None:
    auth = headers.get("authorization", "")
    if auth and not auth.isascii():
        return "the Authorization header"
    cookie = headers.get("cookie", "")
    if "retroscope_token=" in cookie:
        value = cookie.split("retroscope_token=", 1)[1].split(";", 1)[0]
        from urllib.parse import unquote

        if not unquote(value).isascii():
            return "the retroscope_token cookie"
    from urllib.parse import parse_qsl

    for k, v in parse_qsl(query.decode("latin-1"), keep_blank_values=True):
        if k == "token" and not v.isascii():
            return "the token query parameter"
    return None


class RequestGuard:
    """The ASGI middleware (see the module doc): `app.add_middleware(RequestGuard, bound_host=…, allow=[…])`."""

    def __init__(self, app, bound_host: str = "127.0.0.1", allow: Iterable[str] = (),
                 max_body_bytes: int = MAX_BODY_BYTES) -> None:
        self.app = app
        self.policy = HostPolicy(bound_host, allow)
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = _headers(scope)
        path = scope.get("path", "")
        problem = self._check(scope, headers, path)
        if problem is not None:
            status, message = problem
            if scope["type"] == "websocket":
                return await send({"type": "websocket.close", "code": 4403 if status == 403 else 4400,
                                   "reason": message[:120]})
            return await _reply(send, status, message)
        if scope["type"] == "http" and scope.get("method") in STATE_CHANGING | {"GET"}:
            limit = next((n for p, n in BODY_LIMITS.items() if path.startswith(p)), self.max_body_bytes)
            length = headers.get("content-length")
            if length is not None:
                if not length.isdigit():
                    return await _reply(send, 400, "Content-Length must be a number of bytes")
                if int(length) > limit:
                    return await _reply(send, 413, f"request body of {int(length)} bytes is beyond the limit of "
                                                   f"{limit} bytes for {path}")
            elif headers.get("transfer-encoding", "").lower() == "chunked":
                body, too_big = await _read_capped(receive, limit)
                if too_big:
                    return await _reply(send, 413, f"request body beyond the limit of {limit} bytes for {path}")
                receive = _replay(body)
        return await self.app(scope, receive, send)

    def _check(self, scope, headers: dict[str, str], path: str) -> tuple[int, str] | None:
        query = scope.get("query_string", b"")
        if len(query) > MAX_QUERY_BYTES:
            return 414, f"query string of {len(query)} bytes is beyond the limit of {MAX_QUERY_BYTES}"
        bad = _non_ascii_credential(headers, query)
        if bad is not None:
            return 400, f"{bad} holds non-ASCII characters: a RetroScope token is ASCII (hex)"
        changing = scope["type"] == "websocket" or scope.get("method") in STATE_CHANGING
        if not changing or path in ALWAYS_ALLOWED:
            return None
        policy = self.policy
        host = _host_name(headers.get("host", ""))
        if not host or not policy.host_allowed(host):
            return 403, (f"Host {host!r} is not a name of this server (allowed: {policy.describe()}); an operator "
                         f"adds names with 'retroscope serve --allow-host NAME' or {ALLOWED_HOSTS_ENV}")
        origin = headers.get("origin")
        if origin is not None and not policy.origin_allowed(origin):
            return 403, (f"Origin {origin!r} is not this server's (allowed: pages from {policy.describe()}); an "
                         f"operator adds names with 'retroscope serve --allow-host NAME' or {ALLOWED_HOSTS_ENV}")
        return None


async def _reply(send, status: int, message: str) -> None:
    body = json.dumps({"detail": message, "field": None}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


async def _read_capped(receive, limit: int) -> tuple[bytes, bool]:
    chunks, n = [], 0
    while True:
        msg = await receive()
        if msg["type"] != "http.request":
            break
        chunk = msg.get("body", b"")
        n += len(chunk)
        if n > limit:
            return b"", True
        chunks.append(chunk)
        if not msg.get("more_body", False):
            break
    return b"".join(chunks), False


def _replay(body: bytes):
    sent = False

    async def receive():
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return {"type": "http.disconnect"}
    return receive


# --- paths in job params ----------------------------------------------------------------------------------

PATH_PARAMS = ("out", "folder", "library", "overview", "path", "dir", "output", "reference_dir")


def param_path_error(params: Any, data_dir: Path, config_dir: Path | None = None, prefix: str = "params"
                     ) -> tuple[str, str] | None:
    """The first path in job params (any depth) that is neither relative to the data dir (and inside it) nor an
    absolute path inside it: (field, message) for a 422, else None. `config_dir` may only name the server's own.
    Capture ids are not paths."""
    if isinstance(params, dict):
        for key, value in params.items():
            name = f"{prefix}.{key}"
            if key == "config_dir" and value is not None:
                if config_dir is None or not isinstance(value, str) or \
                        Path(value).resolve() != Path(config_dir).resolve():
                    return name, f"{name}: the server uses its own config dir; leave it out"
            elif key in PATH_PARAMS and isinstance(value, str):
                err = _outside(value, Path(data_dir))
                if err:
                    return name, f"{name}: {err}"
            elif isinstance(value, (dict, list)):
                found = param_path_error(value, data_dir, config_dir, name)
                if found:
                    return found
    elif isinstance(params, list):
        for i, value in enumerate(params):
            found = param_path_error(value, data_dir, config_dir, f"{prefix}[{i}]")
            if found:
                return found
    return None


def _outside(value: str, data_dir: Path) -> str | None:
    root = data_dir.resolve()
    p = Path(value)
    if "\0" in value:
        return "a path must not contain NUL"
    target = (p if p.is_absolute() else root / PurePosixPath(value)).resolve()
    if target != root and root not in target.parents:
        return (f"{value!r} lies outside the data dir: give a path relative to it ({root}) or a capture id")
    return None


def resolve_param_paths(params: Any, data_dir: Path) -> Any:
    """Relative paths in params made absolute inside the data dir (after `param_path_error` found none outside)."""
    if isinstance(params, dict):
        return {k: (str((Path(data_dir) / v).resolve()) if k in PATH_PARAMS and isinstance(v, str)
                    and not Path(v).is_absolute() else resolve_param_paths(v, data_dir)) for k, v in params.items()}
    if isinstance(params, list):
        return [resolve_param_paths(v, data_dir) for v in params]
    return params


# --- objective profiles put by a client -------------------------------------------------------------------

def objective_error(changes: dict, profile, camera_modes: Iterable[str]) -> tuple[str, str] | None:
    """What is wrong with a `PUT /objectives/{name}` (after the profile model accepted it): (field, message), or
    None. Finite values in ranges, only the camera's modes, an invertible 2×2 matrix (1e30 ×, modes that do not
    exist, parcentric 1e300 and an empty matrix were accepted, and every snapshot and scan then failed)."""
    import math

    import numpy as np

    modes = set(camera_modes)
    if not (math.isfinite(profile.magnification) and 0.5 <= profile.magnification <= 200):
        return "magnification", f"magnification: must be within [0.5, 200] (got {profile.magnification})"
    for mode, v in profile.um_per_px.items():
        if mode not in modes:
            return "um_per_px", f"um_per_px: camera mode {mode!r} does not exist (modes: {', '.join(sorted(modes))})"
        if not (math.isfinite(v) and 1e-3 <= v <= 1e3):
            return "um_per_px", f"um_per_px[{mode}]: must be within [0.001, 1000] µm/px (got {v})"
    if "matrix" in changes and not profile.matrix and changes.get("matrix") is not None:
        return "matrix", "matrix: give a 2×2 matrix per camera mode (an empty one leaves no camera↔stage calibration)"
    for mode, m in profile.matrix.items():
        if mode not in modes:
            return "matrix", f"matrix: camera mode {mode!r} does not exist (modes: {', '.join(sorted(modes))})"
        a = np.asarray(m, float)
        if a.shape != (2, 2) or not np.all(np.isfinite(a)) or np.abs(a).max() > 1e4 or abs(np.linalg.det(a)) < 1e-9:
            return "matrix", f"matrix[{mode}]: must be a finite, invertible 2×2 matrix in px per µm (got {m})"
    if not (math.isfinite(profile.parfocal_um) and abs(profile.parfocal_um) <= 5000):
        return "parfocal_um", f"parfocal_um: must be within ±5000 µm (got {profile.parfocal_um})"
    if not all(math.isfinite(c) and abs(c) <= 10_000 for c in profile.parcentric_um):
        return "parcentric_um", f"parcentric_um: must be two numbers within ±10000 µm (got {list(profile.parcentric_um)})"
    return None


def token_ok(conn, token: str) -> bool:
    """Whether a request or WebSocket carries the server token (bearer header, the page's cookie or query)."""
    import hmac

    auth = conn.headers.get("authorization", "")
    given = auth[7:].strip() if auth.lower().startswith("bearer ") else None
    given = given or conn.cookies.get("retroscope_token") or conn.query_params.get("token")
    return bool(given) and given.isascii() and hmac.compare_digest(given, token)  # non-ASCII: refused, not a 500
