"""Which worker runs which segment's filter: computed by every worker from the same facts.

Each worker knows the live workers (Zenoh liveliness tokens) and the sensors (acquisition
status), and computes the same assignment without a coordinator: rendezvous hashing with a
load bound, so that every worker gets at most ceil(segments / workers) filters and a worker's
death moves only its own segments (plus the few needed to keep the bound).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable


def _score(worker: str, key: str) -> int:
    # A hash that is the same in every process (Python's hash() is salted per process).
    return int.from_bytes(hashlib.blake2b(f"{worker}|{key}".encode(), digest_size=8).digest(), "big")


def assign(keys: Iterable[str], workers: Iterable[str]) -> dict[str, str]:
    """Map every key ("<suit>/<segment>") to one worker; deterministic for the same sets."""
    keys = sorted(set(keys))
    workers = sorted(set(workers))
    if not workers:
        return {}
    capacity = math.ceil(len(keys) / len(workers))
    load = dict.fromkeys(workers, 0)
    result: dict[str, str] = {}
    for key in keys:
        for worker in sorted(workers, key=lambda w: _score(w, key), reverse=True):
            if load[worker] < capacity:
                result[key] = worker
                load[worker] += 1
                break
    return result
