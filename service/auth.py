"""Bearer tokens with scopes.

Tokens are random secrets (``pm_`` + 43 url-safe characters, 256 bits) handed out once;
the service stores only their hashes. Because a token has full entropy, a salted SHA-256
is enough (a slow KDF protects low-entropy passwords, not random keys) and costs nothing
per request; ``pbkdf2_sha256`` hashes are accepted too. Every stored hash is compared with
:func:`hmac.compare_digest`, and every entry is examined, so the time taken does not tell
which token nearly matched.

Scopes: ``read`` (list and inspect jobs, products), ``submit`` (submit jobs, and cancel
one's own) and ``admin`` (cancel anyone's job, scheduled ones included). A token holds the
scopes listed for it; none implies another (``admin`` alone cannot cancel: that takes
``submit`` too).
"""
from __future__ import annotations

import hashlib
import hmac
import json
import logging
import secrets
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from .errors import AuthError, ScopeError

log = logging.getLogger(__name__)

Scope = Literal["read", "submit", "admin"]
SCOPES: tuple[str, ...] = ("read", "submit", "admin")
PBKDF2_ITERATIONS = 200_000


class TokenEntry(BaseModel):
    """One accepted token, as stored: a name, the hash of the secret, and its scopes."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(..., description="who holds the token (shown in job records as the owner)")
    hash: str = Field(..., description="'sha256$SALT$HEX' or 'pbkdf2_sha256$ITER$SALT$HEX'; never the token")
    scopes: list[Scope] = Field(default_factory=lambda: ["read"], description="read, submit, admin")

    @field_validator("hash")
    @classmethod
    def _hash(cls, v):
        parts = v.split("$")
        if not ((parts[0] == "sha256" and len(parts) == 3) or (parts[0] == "pbkdf2_sha256" and len(parts) == 4)):
            raise ValueError("a token hash is 'sha256$SALT$HEX' or 'pbkdf2_sha256$ITER$SALT$HEX' "
                             "(make one with 'pointmill token NAME')")
        return v


@dataclass(frozen=True)
class Principal:
    name: str
    scopes: frozenset[str]


def new_token() -> str:
    return "pm_" + secrets.token_urlsafe(32)


def hash_token(token: str, *, method: str = "sha256", salt: str | None = None,
               iterations: int = PBKDF2_ITERATIONS) -> str:
    salt = salt if salt is not None else secrets.token_hex(16)
    if method == "sha256":
        return f"sha256${salt}${hashlib.sha256((salt + token).encode()).hexdigest()}"
    if method == "pbkdf2_sha256":
        dk = hashlib.pbkdf2_hmac("sha256", token.encode(), salt.encode(), iterations)
        return f"pbkdf2_sha256${iterations}${salt}${dk.hex()}"
    raise ValueError(f"unknown hash method {method!r}")


def verify_token(token: str, stored: str) -> bool:
    parts = stored.split("$")
    if parts[0] == "sha256":
        _, salt, want = parts
        got = hashlib.sha256((salt + token).encode()).hexdigest()
    elif parts[0] == "pbkdf2_sha256":
        _, it, salt, want = parts
        got = hashlib.pbkdf2_hmac("sha256", token.encode(), salt.encode(), int(it)).hex()
    else:
        return False
    return hmac.compare_digest(got.encode(), want.encode())


class Authenticator:
    """Checks bearer tokens against ``entries`` and, when given, the tokens file ``tokens_file``, which
    is read again whenever it changes (``pointmill token NAME`` while the service runs needs no
    restart). A tokens file that cannot be read keeps the tokens last read from it, with an error
    in the log."""

    def __init__(self, entries: Iterable[TokenEntry], tokens_file: str | Path | None = None):
        self.static = list(entries)
        self.tokens_file = Path(tokens_file) if tokens_file else None
        self._file_entries: list[TokenEntry] = []
        self._stamp = None
        self._lock = threading.Lock()
        self._cache: dict[bytes, Principal] = {}  # sha256(token) -> principal, for pbkdf2 entries
        self._reload()

    @property
    def entries(self) -> list[TokenEntry]:
        self._reload()
        return self.static + self._file_entries

    def _reload(self) -> None:
        if self.tokens_file is None:
            return
        try:
            st = self.tokens_file.stat()
            stamp = (st.st_mtime_ns, st.st_size, st.st_ino)
        except OSError:
            stamp = None
        if stamp == self._stamp:
            return
        with self._lock:
            if stamp == self._stamp:
                return
            try:
                entries = load_tokens_file(self.tokens_file) if stamp is not None else []
            except Exception as exc:  # noqa: BLE001 - a half-edited file must not lock everyone out
                log.error("tokens file %s cannot be read (%s); keeping the %d tokens read before",
                          self.tokens_file, exc, len(self._file_entries))
                self._stamp = stamp
                return
            if self._stamp is not None or entries:
                log.info("tokens file %s: %d tokens", self.tokens_file, len(entries))
            self._file_entries = entries
            self._cache.clear()  # a removed token must stop working
            self._stamp = stamp

    def authenticate(self, authorization: str | None) -> Principal:
        """The principal of an ``Authorization: Bearer ...`` header, or :class:`AuthError`."""
        if not authorization:
            raise AuthError("missing bearer token (send 'Authorization: Bearer <token>')")
        scheme, _, token = authorization.partition(" ")
        token = token.strip()
        if scheme.lower() != "bearer" or not token:
            raise AuthError("the Authorization header must be 'Bearer <token>'")
        entries = self.entries  # the tokens file read again if it changed
        digest = hashlib.sha256(token.encode()).digest()
        cached = self._cache.get(digest)
        if cached is not None:
            return cached
        found: TokenEntry | None = None
        for e in entries:  # no early exit: every entry costs the same
            if verify_token(token, e.hash) and found is None:
                found = e
        if found is None:
            raise AuthError("invalid token")
        p = Principal(found.name, frozenset(found.scopes))
        if found.hash.startswith("pbkdf2"):
            self._cache[digest] = p
        return p

    @staticmethod
    def require(principal: Principal, scope: str) -> Principal:
        if scope not in principal.scopes:
            raise ScopeError(f"token {principal.name!r} lacks the {scope!r} scope "
                             f"(it has: {', '.join(sorted(principal.scopes)) or 'none'})")
        return principal


# -- the tokens file: a JSON list of TokenEntry, written by 'pointmill token NAME' ----------------
def load_tokens_file(path: str | Path) -> list[TokenEntry]:
    p = Path(path)
    if not p.exists():
        return []
    return [TokenEntry(**d) for d in json.loads(p.read_text() or "[]")]


def add_token(path: str | Path, name: str, scopes: Iterable[str]) -> str:
    """Create a token, store its hash in ``path`` and return the token (shown once)."""
    scopes = list(dict.fromkeys(scopes))
    bad = [s for s in scopes if s not in SCOPES]
    if bad:
        raise ValueError(f"unknown scope(s) {bad}; known: {list(SCOPES)}")
    entries = load_tokens_file(path)
    if any(e.name == name for e in entries):
        raise ValueError(f"a token named {name!r} exists already")
    token = new_token()
    entries.append(TokenEntry(name=name, hash=hash_token(token), scopes=scopes))
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(p.suffix + ".tmp")
    tmp.write_text(json.dumps([e.model_dump() for e in entries], indent=2))
    tmp.chmod(0o600)
    tmp.replace(p)
    return token
