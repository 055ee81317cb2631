"""In-memory cache of finished animations: their records, responses derived from them, and the
bytes of their levels.

A record whose job has finished (`done` or `failed`) never changes again; the only thing that
can happen to it is deletion. So the hot read path (status, manifest, levels of a finished
animation) needs neither the metadata store nor the blob store after the first request.

Deletion calls `invalidate`. A request that read a record (or a level) *before* a delete and
stores it *after* the invalidation would bring the deleted animation back, so every store
carries the `epoch` seen before the read, and is dropped when an invalidation happened since.
Single server process per data directory (see README), so no cross-process coherence needed.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

from service.storage.meta import AnimationRecord

TERMINAL = frozenset({"done", "failed"})
MAX_RECORDS = 4096


@dataclass
class _Entry:
    rec: AnimationRecord
    derived: dict[str, bytes] = field(default_factory=dict)


class StreamCache:
    """LRU of finished records (count-bounded) and of level bytes (size-bounded).

    Thread-safe. Records handed out are shared between requests: treat them as read-only.
    """

    def __init__(self, max_level_bytes: int = 64 << 20, max_records: int = MAX_RECORDS) -> None:
        self.max_level_bytes = max_level_bytes
        self.max_records = max_records
        self._lock = threading.Lock()
        self._records: OrderedDict[str, _Entry] = OrderedDict()
        self._levels: OrderedDict[tuple[str, int | str], bytes] = OrderedDict()
        self._levels_of: dict[str, set[int | str]] = {}
        self._level_bytes = 0
        self._epoch = 0

    def epoch(self) -> int:
        """Take this before reading something from storage that you will `put_*` afterwards."""
        return self._epoch

    # -- records ------------------------------------------------------------------------------

    def record(self, anim_id: str) -> AnimationRecord | None:
        with self._lock:
            entry = self._records.get(anim_id)
            if entry is None:
                return None
            self._records.move_to_end(anim_id)
            return entry.rec

    def put_record(self, rec: AnimationRecord, epoch: int) -> None:
        """Keep `rec` if its job has finished and nothing was invalidated since `epoch`."""
        if rec.status not in TERMINAL or self.max_records <= 0:
            return
        with self._lock:
            if epoch != self._epoch or rec.id in self._records:
                return
            self._records[rec.id] = _Entry(rec)
            while len(self._records) > self.max_records:
                self._records.popitem(last=False)

    def derived(self, rec: AnimationRecord, name: str, build: Callable[[], bytes]) -> bytes:
        """A response body computed from the cached `rec` alone (built once, kept with it)."""
        with self._lock:
            entry = self._records.get(rec.id)
            if entry is not None and entry.rec is rec and name in entry.derived:
                return entry.derived[name]
        body = build()
        with self._lock:
            entry = self._records.get(rec.id)
            if entry is not None and entry.rec is rec:
                entry.derived[name] = body
        return body

    # -- levels -------------------------------------------------------------------------------

    def level(self, anim_id: str, k: int | str) -> bytes | None:
        """Cached bytes of part `k` of `anim_id` (a level index, or a name such as a unit's)."""
        with self._lock:
            data = self._levels.get((anim_id, k))
            if data is not None:
                self._levels.move_to_end((anim_id, k))
            return data

    def put_level(self, anim_id: str, k: int | str, data: bytes, epoch: int) -> None:
        """Keep level `k` of `anim_id` (evicting the least recently used levels)."""
        if len(data) > self.max_level_bytes // 4:  # one huge level must not flush the rest
            return
        key = (anim_id, k)
        with self._lock:
            if epoch != self._epoch or key in self._levels:
                return
            self._levels[key] = data
            self._levels_of.setdefault(anim_id, set()).add(k)
            self._level_bytes += len(data)
            while self._level_bytes > self.max_level_bytes:
                (old_id, old_k), old = self._levels.popitem(last=False)
                self._level_bytes -= len(old)
                ks = self._levels_of[old_id]
                ks.discard(old_k)
                if not ks:
                    del self._levels_of[old_id]

    # -- deletion -----------------------------------------------------------------------------

    def invalidate(self, anim_id: str) -> None:
        """Forget everything about `anim_id` (call after deleting it, and again after its
        blobs are gone)."""
        with self._lock:
            self._epoch += 1
            self._records.pop(anim_id, None)
            for k in self._levels_of.pop(anim_id, set()):
                self._level_bytes -= len(self._levels.pop((anim_id, k)))

    def stats(self) -> dict[str, int]:
        with self._lock:
            return {
                "records": len(self._records),
                "levels": len(self._levels),
                "level_bytes": self._level_bytes,
            }
