"""``mavroute keys``: make the key directory of per-UAV signing (docs/TRUST.md).

One call writes, under DIR (created with mode 0700)::

    DIR/ground.key      the detector's and operator's key: serve --signing-key
    DIR/uavs/N.key      UAV N's own key, one per sysid: serve --signing-keys DIR/uavs

Each key is 32 random bytes (the raw form :func:`mavroute.link.codec.load_signing_key` reads;
one that would read as a passphrase, all printable, is drawn again), in a file of mode 0600
created exclusively: an existing key is kept, never overwritten, so a second call with more
sysids adds their keys only. The directory is then read back as ``serve`` reads it, so
anything ``serve`` would refuse is reported here.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

GROUND_FILE = "ground.key"
UAV_DIR = "uavs"


def new_key() -> bytes:
    """32 random bytes that :func:`~mavroute.link.codec.load_signing_key` reads as a raw key."""
    while True:
        key = secrets.token_bytes(32)
        if not all(0x20 <= byte <= 0x7E for byte in key.rstrip(b"\n")):
            return key


def write_key(path: Path) -> bool:
    """Create ``path`` (mode 0600) holding a new key; False when it exists (kept as it is)."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return False
    with os.fdopen(fd, "wb") as f:
        f.write(new_key())
    return True


def make_key_directory(directory, sysids) -> dict:
    """Write the ground key and a key per sysid under ``directory`` (see the module).

    Returns ``{"written": [sysids], "kept": [sysids], "ground": "written" | "kept",
    "warnings": [...]}``. Raises OSError for a directory it cannot create or write, and
    ValueError (from the read back) for one ``serve`` would refuse.
    """
    from .link.codec import load_signing_key, load_signing_keys

    root = Path(directory)
    uavs = root / UAV_DIR
    root.mkdir(mode=0o700, parents=True, exist_ok=True)
    uavs.mkdir(mode=0o700, exist_ok=True)
    ground = "written" if write_key(root / GROUND_FILE) else "kept"
    written, kept = [], []
    for sysid in sorted(sysids):
        (written if write_key(uavs / f"{sysid}.key") else kept).append(sysid)
    keys = load_signing_keys(uavs)
    ground_key = load_signing_key(root / GROUND_FILE)
    if any(bytes(key) == bytes(ground_key) for key in keys.values()):
        raise ValueError(f"{root / GROUND_FILE} is also a UAV's key in {uavs}: give the "
                         f"ground side its own")
    return {"written": written, "kept": kept, "ground": ground,
            "warnings": list(keys.warnings)}
