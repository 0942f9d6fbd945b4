"""Train / val split by whole drone recording (deterministic).

Rule: the split unit is the *drone recording*. highD publishes each recording as two
carriageways (``DEU_LocationALower30-1`` and ``...Upper30-1`` are recording 30 at location A),
so both go to the same side. Within a dataset, the drone recordings are ranked by
``sha1("diffusearch-split-v1/" + key)`` and the first ``ceil(n / 4)`` are ``val``. For the files
in ``../shared/data/commonroad`` this gives: highD val = location B recording 1 (both
carriageways); SinD val = 8111 and 834; exiD has one recording, which is val. A recording of
an unknown dataset is val iff its hash is 0 mod 4.
"""

from __future__ import annotations

import hashlib
import math
import re

_SALT = "diffusearch-split-v1/"
KNOWN_RECORDINGS = {  # drone-recording keys of the shared data set, per dataset
    "highD": ("highD-A30", "highD-A36", "highD-A43", "highD-B1"),
    "SinD": tuple(f"SinD-{k}" for k in ("7281", "8021", "8101", "8111", "831", "834", "851", "852")),
    "exiD": ("exiD-AachenBrand",),
}


def _hash(key: str) -> str:
    return hashlib.sha1((_SALT + key).encode()).hexdigest()


def drone_recording(recording_id: str) -> tuple[str, str]:
    """(dataset, drone-recording key) of a recording id, e.g. ('highD', 'highD-A30')."""
    m = re.match(r"^DEU_Location([A-Z])(?:Lower|Upper)(\d+)-", recording_id)
    if m:
        return "highD", f"highD-{m[1]}{m[2]}"
    m = re.match(r"^CHN_SIND-(\d+)", recording_id)
    if m:
        return "SinD", f"SinD-{m[1]}"
    m = re.match(r"^DEU_(AachenBrand|[A-Za-z]+)-\d+", recording_id)
    if m and m[1] == "AachenBrand":
        return "exiD", f"exiD-{m[1]}"
    return "unknown", recording_id


def _val_keys() -> set[str]:
    out = set()
    for keys in KNOWN_RECORDINGS.values():
        ranked = sorted(keys, key=_hash)
        out |= set(ranked[: math.ceil(len(keys) / 4)])
    return out


_VAL = _val_keys()


def split_of(recording_id: str) -> str:
    """``"train"`` or ``"val"`` for a recording id (see the module docstring for the rule)."""
    dataset, key = drone_recording(recording_id)
    known = any(key in keys for keys in KNOWN_RECORDINGS.values())
    if known:
        return "val" if key in _VAL else "train"
    return "val" if int(_hash(key), 16) % 4 == 0 else "train"
