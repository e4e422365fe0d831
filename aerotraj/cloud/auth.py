"""Per-drone tokens, stored hashed (scrypt, per-drone salt) in DATA/drones.json.

A token is shown once, when the drone is added; the service keeps only its hash and compares in
constant time. Nothing here logs a token.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import re
import secrets
from pathlib import Path

from aerotraj.errors import InputError

_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
_SCRYPT = dict(n=2**14, r=8, p=1, dklen=32)


def _hash(token: str, salt: bytes) -> bytes:
    return hashlib.scrypt(token.encode(), salt=salt, **_SCRYPT)


def valid_id(value: str) -> bool:
    return bool(_ID.match(value or ""))


class DroneRegistry:
    def __init__(self, path: Path):
        self.path = Path(path)
        self._drones: dict[str, dict] = json.loads(self.path.read_text()) if self.path.exists() else {}

    def add(self, drone_id: str) -> str:
        """Register (or re-key) a drone; returns its new token, which is not stored."""
        if not valid_id(drone_id):
            raise InputError("drone_id", drone_id, "1-64 characters of letters, digits, '_', '.', '-'")
        token = secrets.token_urlsafe(32)
        salt = secrets.token_bytes(16)
        self._drones[drone_id] = {"salt": salt.hex(), "hash": _hash(token, salt).hex()}
        self._save()
        return token

    def verify(self, drone_id: str, token: str) -> bool:
        entry = self._drones.get(drone_id)
        if entry is None or not isinstance(token, str) or len(token) > 256:
            # Hash anyway so an unknown id costs the same time as a wrong token.
            _hash(token if isinstance(token, str) else "", b"\0" * 16)
            return False
        return hmac.compare_digest(_hash(token, bytes.fromhex(entry["salt"])), bytes.fromhex(entry["hash"]))

    def __contains__(self, drone_id: str) -> bool:
        return drone_id in self._drones

    def _save(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            json.dump(self._drones, f, indent=1)
        tmp.replace(self.path)
