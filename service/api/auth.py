"""Bearer API keys: admin keys may do everything, client keys may only localize.

A missing or unknown key is 401 (with ``WWW-Authenticate: Bearer``); a client key on an admin route is 403.
In keyless development mode (no key configured, loopback only) every request is admitted as admin.

Routes receive a :class:`Caller`: the role and the key's identity (a name for logs, metrics and ownership of
jobs and device state; never the key itself). Identities come from the configured entries (``name:key``, or a
bare key named from its hash: :func:`service.api.settings.parse_key_entries`). The identity is also put on
``request.state.identity`` (for the request log line) and on the log context (:mod:`service.api.logs`).
"""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass
from enum import Enum
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .logs import bind_identity
from .problems import Problem
from .settings import Settings, identity_of_key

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

__all__ = ["DEV_IDENTITY", "Caller", "Role", "caller_of", "identity_of_key", "optional_caller"]


def _lookup(key: str, table: dict[str, str]) -> str | None:
    """The identity of ``key`` in ``table`` ({key: name}), comparing SHA-256 digests in constant time against
    every entry (no early exit, so the answer's timing says nothing about which key or prefix matched)."""
    digest = hashlib.sha256(key.encode()).digest()
    found: str | None = None
    for k, name in table.items():
        if hmac.compare_digest(digest, hashlib.sha256(k.encode()).digest()) and found is None:
            found = name
    return found


def _identify(settings: Settings, key: str) -> Caller | None:
    admin, client = settings.key_identities()
    name = _lookup(key, admin)
    if name is not None:
        return Caller(Role.ADMIN, name)
    name = _lookup(key, client)
    return Caller(Role.CLIENT, name) if name is not None else None


def _bind(request: Request, caller: Caller) -> Caller:
    request.state.identity = caller.identity
    request.state.role = caller.role.value
    bind_identity(caller.identity)
    return caller


def caller_of(request: Request, creds: HTTPAuthorizationCredentials | None) -> Caller:
    """The caller's role and identity, or raise 401."""
    settings = request.app.state.settings
    if not settings.auth_enabled:
        return _bind(request, Caller(Role.ADMIN, DEV_IDENTITY))
    if creds is None or not creds.credentials:
        raise Problem("unauthorized", "send 'Authorization: Bearer <key>'", headers={"WWW-Authenticate": "Bearer"})
    caller = _identify(settings, creds.credentials)
    if caller is None:
        raise Problem("unauthorized", "unknown API key", headers={"WWW-Authenticate": "Bearer"})
    return _bind(request, caller)


def optional_caller(request: Request) -> Caller | None:
    """The caller when the request carries a valid key (or in keyless mode), else None; never raises. For
    answers that anyone may get but that show admins more (``/readyz``, error bodies)."""
    settings = request.app.state.settings
    if not settings.auth_enabled:
        return Caller(Role.ADMIN, DEV_IDENTITY)
    scheme, _, key = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer" or not key.strip():
        return None
    return _identify(settings, key.strip())


def is_admin(request: Request) -> bool:
    """True when the request carries an admin key (or the service runs keyless, loopback only)."""
    caller = optional_caller(request)
    return caller is not None and caller.role is Role.ADMIN


Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)]


async def require_client(request: Request, creds: Credentials) -> Caller:
    """Dependency of the localization routes: any valid key. (Async, so that the identity it binds to the log
    context stays bound for the rest of the request.)"""
    return caller_of(request, creds)


async def require_admin(request: Request, creds: Credentials) -> Caller:
    """Dependency of the admin routes: an admin key (403 for a client key)."""
    caller = caller_of(request, creds)
    if caller.role is not Role.ADMIN:
        raise Problem("forbidden", "admin routes need an admin API key")
    return caller


ClientCaller = Annotated[Caller, Depends(require_client)]
AdminCaller = Annotated[Caller, Depends(require_admin)]
