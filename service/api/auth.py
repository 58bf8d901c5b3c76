"""Bearer API keys: admin keys may do everything, client keys may only localize.

A missing or unknown key is 401 (with ``WWW-Authenticate: Bearer``); a client key on an admin route is 403.
In keyless development mode (no key configured, loopback only) every request is admitted as admin.
"""

from __future__ import annotations

import hmac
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


def _match(key: str, keys: frozenset[str]) -> bool:
    found = False
    for k in keys:  # constant time per key, no early exit
        found |= hmac.compare_digest(key.encode(), k.encode())
    return found


def role_of(request: Request, creds: HTTPAuthorizationCredentials | None) -> Role:
    """The caller's role, or raise 401."""
    settings = request.app.state.settings
    if not settings.auth_enabled:
        return Role.ADMIN
    if creds is None or not creds.credentials:
        raise Problem("unauthorized", "send 'Authorization: Bearer <key>'", headers={"WWW-Authenticate": "Bearer"})
    if _match(creds.credentials, settings.admin_keys):
        return Role.ADMIN
    if _match(creds.credentials, settings.client_keys):
        return Role.CLIENT
    raise Problem("unauthorized", "unknown API key", headers={"WWW-Authenticate": "Bearer"})


Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)]


def require_client(request: Request, creds: Credentials) -> Role:
    """Dependency of the localization routes: any valid key."""
    return role_of(request, creds)


def require_admin(request: Request, creds: Credentials) -> Role:
    """Dependency of the admin routes: an admin key (403 for a client key)."""
    role = role_of(request, creds)
    if role is not Role.ADMIN:
        raise Problem("forbidden", "admin routes need an admin API key")
    return role
