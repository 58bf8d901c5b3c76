"""Bearer API keys: admin keys may do everything, client keys may only localize.

A missing or unknown key is 401 (with ``WWW-Authenticate: Bearer``); a client key on an admin route is 403.
In keyless development mode (no key configured, loopback only) every request is admitted as admin.

Routes receive a :class:`Caller`: the role and the key's identity (a name for logs, metrics and ownership of
jobs and device state; never the key itself).
"""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass
from enum import Enum
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .problems import Problem

bearer_scheme = HTTPBearer(
    auto_error=False,
    scheme_name="apiKey",
    description="`Authorization: Bearer <key>`. Admin keys (MARLOC_ADMIN_API_KEYS) may use every endpoint; "
    "client keys (MARLOC_CLIENT_API_KEYS) may only localize.",
)


class Role(str, Enum):
    CLIENT = "client"
    ADMIN = "admin"


@dataclass(frozen=True)
class Caller:
    """Who is calling: ``role`` and ``identity`` (the key identity's name; ``dev`` in keyless mode)."""

    role: Role
    identity: str


DEV_IDENTITY = "dev"


def identity_of_key(key: str) -> str:
    """The name of a bare key: derived from its hash, the same on every replica and after restarts."""
    return "key-" + hashlib.sha256(key.encode()).hexdigest()[:12]


def _match(key: str, keys: frozenset[str]) -> bool:
    found = False
    for k in keys:  # constant time per key, no early exit
        found |= hmac.compare_digest(key.encode(), k.encode())
    return found


def caller_of(request: Request, creds: HTTPAuthorizationCredentials | None) -> Caller:
    """The caller's role and identity, or raise 401."""
    settings = request.app.state.settings
    if not settings.auth_enabled:
        return Caller(Role.ADMIN, DEV_IDENTITY)
    if creds is None or not creds.credentials:
        raise Problem("unauthorized", "send 'Authorization: Bearer <key>'", headers={"WWW-Authenticate": "Bearer"})
    if _match(creds.credentials, settings.admin_keys):
        return Caller(Role.ADMIN, identity_of_key(creds.credentials))
    if _match(creds.credentials, settings.client_keys):
        return Caller(Role.CLIENT, identity_of_key(creds.credentials))
    raise Problem("unauthorized", "unknown API key", headers={"WWW-Authenticate": "Bearer"})


Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)]


def require_client(request: Request, creds: Credentials) -> Caller:
    """Dependency of the localization routes: any valid key."""
    return caller_of(request, creds)


def require_admin(request: Request, creds: Credentials) -> Caller:
    """Dependency of the admin routes: an admin key (403 for a client key)."""
    caller = caller_of(request, creds)
    if caller.role is not Role.ADMIN:
        raise Problem("forbidden", "admin routes need an admin API key")
    return caller


ClientCaller = Annotated[Caller, Depends(require_client)]
AdminCaller = Annotated[Caller, Depends(require_admin)]
