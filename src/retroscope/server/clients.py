"""Who is asking: each client's secret (its credential) and its public id (what `/status`, messages, events and
logs show). The public id is never a credential (issue 16).

The handshake:

- The server issues a secret on first contact: the page (`GET /`) sets it as the HttpOnly cookie
  `retroscope_client_secret`; `POST /api/v1/client` and `POST /api/v1/lease` (for a client that has none) set
  the cookie and return it in their JSON as `secret`, for API clients, which send it back in the
  `X-Client-Secret` header (`retroscope.client.Microscope` does).
- A secret is `<nonce>.<tag>`, tag = HMAC-SHA256(server key, nonce): only secrets this server issued count. The
  key lives in the config dir (`client-key`, mode 0600), so a secret outlives a restart, and so does the lease
  bound to it.
- The public id is `c-` + 16 hex digits of SHA-256 of the secret: it names the client and cannot be turned
  back into the secret. A request without a valid secret is anonymous (`anon:<address>`): it may act while
  nobody holds the lease, never as the lease's holder. A secret in the header that this server did not issue is
  a 403; one in the cookie is ignored (another server on the same host may have set it).
- `X-Client-Id` (or the `client` query) is only a label a client gives itself: the lease's default name and a
  word in the logs, never who it is.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass
from pathlib import Path

from fastapi import Request

from retroscope.server.errors import ServerError

SECRET_HEADER = "x-client-secret"
SECRET_COOKIE = "retroscope_client_secret"
LABEL_HEADER = "x-client-id"
KEY_FILE = "client-key"
MAX_LABEL = 64


def load_or_create_secret(path: Path) -> tuple[str, bool]:
    """The secret kept in `path` (created with mode 0600 on first use); returns (secret, created)."""
    path = Path(path)
    if path.exists():
        value = path.read_text(encoding="utf-8").strip()
        if value:
            return value, False
    path.parent.mkdir(parents=True, exist_ok=True)
    value = secrets.token_hex(24)  # never starts with "-" (a command line would read it as an option)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(value + "\n", encoding="utf-8")
    tmp.chmod(0o600)
    tmp.replace(path)
    return value, True


@dataclass(frozen=True)
class Caller:
    """One request's client: `id` is its public id; `secret` is None for an anonymous request."""

    id: str
    label: str | None
    secret: str | None
    host: str

    @property
    def anonymous(self) -> bool:
        return self.secret is None

    def who(self) -> str:
        """For logs and the e-stop's "by": the public id, the label it gives itself, the address."""
        label = f" {self.label!r}" if self.label else ""
        return f"{self.id}{label} from {self.host}"


class ClientKeys:
    """Issues and checks client secrets (see the module doc)."""

    def __init__(self, config_dir: Path) -> None:
        key, _ = load_or_create_secret(Path(config_dir) / KEY_FILE)
        self._key = key.encode("ascii")

    def _tag(self, nonce: str) -> str:
        return hmac.new(self._key, nonce.encode("ascii"), hashlib.sha256).hexdigest()[:32]

    def issue(self) -> str:
        nonce = secrets.token_hex(16)
        return f"{nonce}.{self._tag(nonce)}"

    def valid(self, secret: str) -> bool:
        nonce, _, tag = secret.partition(".")
        if not (secret.isascii() and len(nonce) == 32 and len(tag) == 32):
            return False
        return hmac.compare_digest(tag, self._tag(nonce))

    @staticmethod
    def public_id(secret: str) -> str:
        return "c-" + hashlib.sha256(secret.encode("ascii")).hexdigest()[:16]

    def caller(self, conn, strict: bool = True) -> Caller:
        """The client of a request or WebSocket (`conn` has `headers`, `cookies`, `query_params`, `client`).
        `strict=False` (the emergency stop: always allowed) takes a bad secret for none instead of a 403."""
        host = conn.client.host if conn.client else "unknown"
        label = (conn.headers.get(LABEL_HEADER) or conn.query_params.get("client") or "")[:MAX_LABEL] or None
        secret = conn.headers.get(SECRET_HEADER)
        if secret:
            if not self.valid(secret):
                if not strict:
                    return Caller(f"anon:{host}", label, None, host)
                raise ServerError(403, "X-Client-Secret: not a secret this server issued (get one with POST "
                                       "/api/v1/client; the client's public id is not its secret)", "X-Client-Secret")
        else:
            secret = conn.cookies.get(SECRET_COOKIE)
            if secret and not self.valid(secret):
                secret = None  # another server's cookie on the same host, or a stale one
        if not secret:
            return Caller(f"anon:{host}", label, None, host)
        return Caller(self.public_id(secret), label, secret, host)


def set_secret_cookie(response, secret: str) -> None:
    """The browser keeps the secret where page scripts cannot read it; it goes with every same-site request."""
    response.set_cookie(SECRET_COOKIE, secret, httponly=True, samesite="strict", path="/", max_age=10 * 365 * 86400)


def current_caller(request: Request) -> Caller:
    """FastAPI dependency: the request's client (403 for a secret this server did not issue)."""
    return request.app.state.clients.caller(request)


def client_id(request: Request) -> str:
    """FastAPI dependency: the request's public client id (see the module doc), what the services are given."""
    return current_caller(request).id
