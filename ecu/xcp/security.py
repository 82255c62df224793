"""Seed and key for the XCP resources (GET_SEED / UNLOCK), and where the secret comes from.

key = the first :data:`KEY_LEN` bytes of HMAC-SHA256(secret, resource byte || seed). The seed
is :data:`SEED_LEN` bytes from the operating system's CSPRNG (``os.urandom``; a ``[xcp] rng_seed``
other than 0 gives a reproducible PRNG sequence instead, for tests only), so a recorded key never
unlocks a later session and no number of seeds predicts the next.

The secret is the user's, never a constant of this project's documentation. In this order:

1. the environment variable ``ETC_XCP_SECRET`` (its text);
2. the file ``[xcp] secret_file`` names (its first line; ``ecu --set xcp.secret_file=PATH``);
3. otherwise :data:`DEVELOPMENT_SECRET`, and the ECU warns on every start that the
   calibration and measurement access is then open to anyone who reads this file.

A master computes the key with :func:`compute_key` (pyxcp: ``c.General.seed_n_key_function``,
see the README).
"""

from __future__ import annotations

import hashlib
import hmac
import os
from pathlib import Path

SEED_LEN = 6
KEY_LEN = 6
ENV_VAR = "ETC_XCP_SECRET"
#: Used only when no secret is provisioned; the ECU then warns loudly.
DEVELOPMENT_SECRET = "etc-emulator development secret: provision your own"


class SecretError(ValueError):
    """The configured secret cannot be read (one-line message)."""


def load_secret(secret_file: str | Path | None = None) -> tuple[bytes, str]:
    """(secret, where it came from): ``"environment"``, the file name, or ``"development"``."""
    text = os.environ.get(ENV_VAR)
    if text:
        return text.encode("utf-8"), "environment"
    if secret_file:
        try:
            line = Path(secret_file).read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise SecretError(f"cannot read XCP secret file {secret_file}: {getattr(exc, 'strerror', None) or exc}") from None
        if not line or not line[0].strip():
            raise SecretError(f"XCP secret file {secret_file} is empty")
        return line[0].strip().encode("utf-8"), str(secret_file)
    return DEVELOPMENT_SECRET.encode("utf-8"), "development"


def compute_key(secret: bytes, resource: int, seed: bytes) -> bytes:
    """The key that unlocks ``resource`` (one RES_* bit) for ``seed``."""
    return hmac.new(secret, bytes((resource & 0xFF,)) + bytes(seed), hashlib.sha256).digest()[:KEY_LEN]


def seed_n_key_function(resource: int, seed: bytes) -> bytes:
    """pyxcp's ``seed_n_key_function`` signature, with the secret from the environment (or the
    development default), for a master on the same host as the ECU."""
    secret, _ = load_secret(None)
    return compute_key(secret, resource, seed)
