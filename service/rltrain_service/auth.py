"""API keys: created and revoked with ``rltrain keys``, stored as sha256 hashes, checked per request.

A key belongs to a user (a name); every job belongs to the user whose key created it, and no other
user's key can see it. ``RLTRAIN_API_KEY`` set for ``serve`` is an operator key that is always valid,
as user ``operator``. With auth off (loopback only) everyone is user ``local``.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import secrets
from dataclasses import dataclass
from datetime import timedelta

from sqlalchemy import bindparam, select, update
from sqlalchemy.exc import SQLAlchemyError

from rltrain_service.db.engine import Database
from rltrain_service.db.models import ApiKey, utcnow
from rltrain_service.errors import NotFound, Unauthorized
from rltrain_service.settings import Settings

KEY_PREFIX = "rlt_"
OPERATOR = "operator"
LOCAL = "local"
#: Users no key may be created for: ``operator`` is the operator key's, ``local`` everyone's with auth off.
RESERVED_USERS = frozenset({OPERATOR, LOCAL})
LAST_USED_RESOLUTION = timedelta(minutes=1)

log = logging.getLogger("rltrain.api")


@dataclass(frozen=True)
class Principal:
    """Who is calling: the user jobs are scoped to."""

    user: str
    key_id: str | None = None


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def create_key(db: Database, user: str, name: str | None = None) -> tuple[ApiKey, str]:
    """A new key for ``user``; the secret is returned once and only its hash is stored."""
    if not user or len(user) > 100 or not user.replace("-", "").replace("_", "").replace(".", "").isalnum():
        raise ValueError("user names are 1-100 letters, digits, '-', '_' or '.'")
    if user.lower() in RESERVED_USERS:
        raise ValueError(f"the user name '{user}' is reserved (the operator key's and the no-auth user's); "
                         "pick another")
    secret = KEY_PREFIX + secrets.token_urlsafe(32)
    row = ApiKey(id=f"key_{secrets.token_hex(6)}", user=user, name=name, prefix=secret[:10],
                 key_hash=hash_key(secret), created_at=utcnow())
    with db.write() as session:
        session.add(row)
    return row, secret


def list_keys(db: Database) -> list[ApiKey]:
    with db.read() as session:
        return list(session.scalars(select(ApiKey).order_by(ApiKey.pk)))


def revoke_key(db: Database, key_id: str) -> ApiKey:
    with db.write() as session:
        row = session.scalar(select(ApiKey).where(ApiKey.id == key_id))
        if row is None:
            raise NotFound(f"no API key '{key_id}'")
        row.revoked_at = row.revoked_at or utcnow()
        return row


def without_database(settings: Settings, presented: str | None) -> Principal | None:
    """The principal when no stored key is needed to tell (auth off, the operator key); None when it is.
    Raises ``Unauthorized`` when auth is on and no key is presented."""
    if not settings.auth:
        return Principal(LOCAL)
    if not presented:
        raise Unauthorized()
    if settings.api_key and hmac.compare_digest(presented.encode(), settings.api_key.encode()):
        return Principal(OPERATOR)
    return None


def authenticate(db: Database, settings: Settings, presented: str | None) -> Principal:
    """The principal a presented key stands for; raises ``Unauthorized`` when auth is on and it is bad.
    Records a stored key's use (at most once a minute)."""
    principal, unrecorded = look_up(db, settings, presented)
    if unrecorded is not None:
        note_use(db, unrecorded)
    return principal


# Built once, and read as a Core row rather than an ORM object: every request with a stored key runs it
# (an inline lookup took 240-340 us with the ORM object, 80-120 us with this; a GET /jobs/{id} is 1.4-2.6 ms).
_KEY_BY_HASH = select(ApiKey.id, ApiKey.user, ApiKey.revoked_at, ApiKey.last_used_at).where(
    ApiKey.key_hash == bindparam("key_hash"))


def look_up(db: Database, settings: Settings, presented: str | None) -> tuple[Principal, str | None]:
    """``authenticate`` without recording the use: the principal, and the stored key's id when its use is
    due to be recorded (``note_use``; None for auth off, the operator key, and a key whose last use is less
    than a minute old, so that a busy client does not turn every request into a write). Only reads."""
    known = without_database(settings, presented)
    if known is not None:
        return known, None
    assert presented is not None  # without_database refused a missing key
    with db.read_connection() as connection:
        row = connection.execute(_KEY_BY_HASH, {"key_hash": hash_key(presented)}).first()
    if row is None or row.revoked_at is not None:
        raise Unauthorized("invalid or revoked API key")
    if row.user.lower() in RESERVED_USERS:  # made before the names were reserved: it must not act as them
        raise Unauthorized(f"this key's user name '{row.user}' is reserved; create a key for another user")
    unrecorded = row.last_used_at is None or utcnow() - row.last_used_at >= LAST_USED_RESOLUTION
    return Principal(row.user, row.id), row.id if unrecorded else None


def note_use(db: Database, key_id: str) -> None:
    """Record that a key was used now. A failed write never fails the request."""
    try:
        with db.write() as session:
            session.execute(update(ApiKey).where(ApiKey.id == key_id).values(last_used_at=utcnow()))
    except SQLAlchemyError:
        log.warning("could not record the use of API key %s", key_id, exc_info=True)


def bearer_token(header: str | None) -> str | None:
    if not header:
        return None
    scheme, _, token = header.partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else None


def ensure_first_key(db: Database, settings: Settings) -> str | None:
    """On a first start with auth on and no key anywhere, create one for user ``default`` and save it
    to ``settings.key_file`` (readable by the owner only). Returns the new secret, or None."""
    if not settings.auth or settings.api_key:
        return None
    if any(k.revoked_at is None for k in list_keys(db)):
        return None
    _, secret = create_key(db, "default", "created on first start")
    settings.data_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    fd = os.open(settings.key_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secret + "\n")
    os.chmod(settings.key_file, 0o600)
    return secret
