"""API keys (constant-time comparison, never logged) and signed, expiring read tokens."""

from __future__ import annotations

import base64
import hashlib
import hmac
import os
import secrets
import time
from dataclasses import dataclass
from pathlib import Path

from service.settings import Settings, key_id

ANONYMOUS = "anonymous"


@dataclass(frozen=True)
class Principal:
    """Who is calling: `owner` is a key id, or "anonymous" (no key, or an open server).

    `admin`: may list, read and delete every tenant's animations (an admin key id, or the open
    server, where every caller is the same anonymous tenant anyway).
    """

    owner: str
    authenticated: bool
    admin: bool = False

    def owns(self, owner: str) -> bool:
        """True when this caller may manage (list, read, delete) what `owner` uploaded."""
        return self.authenticated and (self.admin or owner == self.owner)


class KeyRing:
    """Checks bearer values against the configured API keys."""

    def __init__(self, settings: Settings) -> None:
        self._keys = [k.get_secret_value().encode() for k in settings.api_keys]
        owners = settings.key_owners  # key rotation: a new key acting as an older key's tenant
        self._ids = {key: owners.get(key_id(key.decode()), key_id(key.decode()))
                     for key in self._keys}  # fmt: skip
        self.admin_ids = frozenset(settings.admin_key_ids)

    @property
    def open(self) -> bool:
        return not self._keys

    def match(self, presented: str | None) -> str | None:
        """The tenant (key id, or the one `key_owners` maps it to) of `presented` if it is a
        configured key, else None (constant time)."""
        if not presented:
            return None
        value = presented.encode()
        found: bytes | None = None
        for key in self._keys:  # compare against every key: timing does not reveal which one
            if hmac.compare_digest(value, key):
                found = key
        return self._ids[found] if found is not None else None


def load_secret(settings: Settings) -> bytes:
    """The read-token secret: configured, or random and kept in `<data_dir>/token_secret`."""
    if settings.token_secret is not None:
        return settings.token_secret.get_secret_value().encode()
    path = Path(settings.data_dir) / "token_secret"
    try:
        return path.read_bytes()
    except FileNotFoundError:
        pass
    path.parent.mkdir(parents=True, exist_ok=True)
    secret = secrets.token_bytes(32)
    tmp = path.with_suffix(".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(secret)
    os.replace(tmp, path)
    return secret


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


class TokenSigner:
    """Read tokens `<expiry unix seconds>.<base64url HMAC-SHA256(id.expiry)>`."""

    def __init__(self, secret: bytes, ttl_s: int) -> None:
        self._secret = secret
        self.ttl_s = ttl_s

    def _sig(self, anim_id: str, expires: int) -> str:
        msg = f"read:{anim_id}:{expires}".encode()
        return _b64(hmac.new(self._secret, msg, hashlib.sha256).digest())

    def issue(self, anim_id: str, now: float | None = None) -> tuple[str, int]:
        """(token, expiry unix time) granting read access to `anim_id`."""
        expires = int((time.time() if now is None else now) + self.ttl_s)
        return f"{expires}.{self._sig(anim_id, expires)}", expires

    def check(self, anim_id: str, token: str, now: float | None = None) -> bool:
        """True when `token` is a valid, unexpired read token for `anim_id`."""
        exp_text, _, sig = token.partition(".")
        if not exp_text.isdigit() or not sig or len(exp_text) > 12:
            return False
        expires = int(exp_text)
        if expires < (time.time() if now is None else now):
            return False
        return hmac.compare_digest(sig.encode(), self._sig(anim_id, expires).encode())
