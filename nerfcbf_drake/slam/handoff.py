"""The hand-off from the control thread to the mapping side, and what the mapping side did.

With `--mapping thread` the control thread never touches the live map: it decides which
frames become keyframes and when the map must grow to hold the camera's surroundings, and puts those
decisions into a `MappingInbox` (an append to a deque: O(1), no lock the mapping thread holds
while it trains). The mapping thread takes everything queued, in order, before each
refinement step: window moves, keyframe insertion and fusion, then training and the commit
of a new snapshot, all under the core's map lock, which only it takes. Tracking and foresight
read committed snapshots (`NerfMap.commit`: a copy of the grid per commit, swapped in under a
lock held only for the swap), so they never see a half-updated map and never wait for one.

`MappingStats` counts the mapping side's work (keyframes fused, training steps, commits and
their wall-clock time) for metrics.json's throughput fields.
"""

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Deque, List, Optional, Protocol, Union

import numpy as np

from nerfcbf_drake import thread_budget

LOGGER = logging.getLogger(__name__)
STOP_TIMEOUT_S = 60.0  # seconds `MappingWorker.stop` waits for the current step.
# Keyframes queued at most; beyond, the oldest is dropped (counted): a mapping side that
# falls this far behind (about 8 s of keyframes of a four-camera rig) maps what is recent.
INBOX_CAPACITY = 64


class MappingCore(Protocol):
    """What the mapping side calls on its `slam.core.NerfSlamCore`."""

    stats: "MappingStats"

    def add_keyframe(self, color: Any, depth: Any, X_WC: Any, counts_for_policy: bool) -> None:
        """Inserts and fuses a keyframe (under the map lock)."""

    def cover(self, X_WC: Any) -> bool:
        """Grows the map to hold a camera at `X_WC`'s surroundings if need be (and commits
        where readers need it)."""

    def take_inbox(self) -> int:
        """Applies the inbox; returns the keyframes added."""

    def map_step(self) -> Any:
        """A refinement step and a commit."""


@dataclass
class KeyframeItem:
    """A frame to insert and fuse (copies of its images) at pose `X_WC`; the keyframe policy
    counted it on the control thread already."""

    color: np.ndarray
    depth: np.ndarray
    X_WC: np.ndarray
    queued_at: float = field(default_factory=time.perf_counter)
    keyframes = 1  # What it adds to the inbox's keyframe count.

    def apply(self, core: MappingCore) -> int:
        core.add_keyframe(self.color, self.depth, self.X_WC, counts_for_policy=False)
        core.stats.handoff_latency_s.append(time.perf_counter() - self.queued_at)
        return 1


@dataclass
class CoverItem:
    """Grow the map to hold the surroundings of a camera at `X_WC` (`NerfSlamCore.cover`)."""

    X_WC: np.ndarray
    keyframes = 0

    def apply(self, core: MappingCore) -> int:
        core.cover(self.X_WC)
        return 0


InboxItem = Union[KeyframeItem, CoverItem]


class MappingInbox:
    """Keyframes and growth requests from the control thread, taken in order by the
    mapping side. Its lock guards the queue alone, held for an append or a swap (never while
    anything maps), so `put_*` never waits for mapping."""

    def __init__(self, capacity: int = INBOX_CAPACITY) -> None:
        self.capacity = int(capacity)
        self._items: Deque[InboxItem] = deque()
        self._lock = threading.Lock()
        self.dropped = 0  # Keyframes dropped because the inbox was full.

    def __len__(self) -> int:
        return len(self._items)

    @property
    def keyframes(self) -> int:
        """Keyframes waiting for the mapping side."""
        with self._lock:
            return sum(item.keyframes for item in self._items)

    @property
    def cover_pending(self) -> bool:
        """Whether a growth request waits (the control thread asks once per growth)."""
        with self._lock:
            return any(not item.keyframes for item in self._items)

    def put_keyframe(self, color: np.ndarray, depth: np.ndarray, X_WC: np.ndarray) -> None:
        item = KeyframeItem(np.array(color, np.uint8), np.array(depth, np.float32), np.array(X_WC))
        with self._lock:
            queued = [i for i in self._items if i.keyframes]
            if len(queued) >= self.capacity:
                self._items.remove(queued[0])  # The oldest keyframe.
                self.dropped += 1
            self._items.append(item)

    def put_cover(self, X_WC: np.ndarray) -> None:
        with self._lock:
            self._items.append(CoverItem(np.array(X_WC, dtype=np.float64)))

    def take(self) -> List[InboxItem]:
        """Everything queued, oldest first (the mapping side's call)."""
        with self._lock:
            items, self._items = list(self._items), deque()
        return items


@dataclass
class MappingStats:
    """What the mapping side did, counted by the thread that maps."""

    keyframes_fused: int = 0  # Keyframes inserted (and fused into the grid, by default).
    training_steps: int = 0
    training_s: float = 0.0  # Wall-clock seconds in training steps.
    commits: int = 0
    commit_s: float = 0.0  # Wall-clock seconds building and swapping snapshots.
    window_moves: int = 0
    rounds: int = 0  # Times the mapping thread took the inbox.
    inbox_s: float = 0.0  # Wall-clock seconds applying the inbox (insertion, fusion, moves).
    # Seconds from each handed-off keyframe's queueing to its insertion (thread mode).
    handoff_latency_s: List[float] = field(default_factory=list)

    def summary(self, wall_s: Optional[float] = None) -> dict:
        """metrics.json's `mapping_*` fields; rates per second of `wall_s` (the episode's
        wall-clock time) when given."""
        latency = np.asarray(self.handoff_latency_s, dtype=np.float64)
        out = {
            "mapping_keyframes_fused": self.keyframes_fused,
            "mapping_training_steps": self.training_steps,
            "mapping_training_s": self.training_s,
            "mapping_commits": self.commits,
            "mapping_commit_s": self.commit_s,
            "mapping_window_moves": self.window_moves,
            "mapping_rounds": self.rounds,
            "mapping_inbox_s": self.inbox_s,
            "mapping_handoff_latency_s_p50": (
                float(np.percentile(latency, 50)) if latency.size else None
            ),
            "mapping_handoff_latency_s_max": float(latency.max()) if latency.size else None,
        }
        if wall_s is not None and wall_s > 0:
            out["mapping_training_steps_per_s"] = self.training_steps / wall_s
            out["mapping_keyframes_fused_per_s"] = self.keyframes_fused / wall_s
        return out


def warm_up_optimisers() -> None:
    """Constructs a throwaway torch optimiser, on the calling thread: torch imports hundreds
    of modules at the first one (seconds of Python holding the GIL), which the mapping
    thread's first step would otherwise do while the control loop runs beside it."""
    import torch

    torch.optim.Adam([torch.zeros(1, requires_grad=True)])


class MappingWorker:
    """The mapping thread: each time it is woken, it applies what the inbox holds
    (`NerfSlamCore.take_inbox`) and, when keyframes came, runs a refinement step and commits
    (`NerfSlamCore.map_step`). Started on the first `wake`; a failed step is logged and the
    map keeps its last snapshot."""

    def __init__(self, core: MappingCore, stop_timeout_s: float = STOP_TIMEOUT_S) -> None:
        self.core = core
        self.stop_timeout_s = stop_timeout_s
        warm_up_optimisers()
        self._work = threading.Event()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def wake(self) -> None:
        """Asks for a round of mapping (never waits)."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._loop, name="nerf-mapping", daemon=True)
            self._thread.start()
        self._work.set()

    def _loop(self) -> None:
        thread_budget.enter_mapping_thread()
        while not self._stop.is_set():
            if not self._work.wait(timeout=0.5):
                continue
            self._work.clear()
            try:
                if self.core.take_inbox():
                    self.core.map_step()
            except Exception:  # A failed step must not take the robot's estimator down.
                LOGGER.exception("mapping step failed; the map keeps its last snapshot")

    def stop(self) -> None:
        """Stops the thread, waiting for its current step (at most `stop_timeout_s`), then
        inserts what is still queued on the calling thread (fused, not trained), so no
        keyframe handed over is lost.

        A daemon thread still inside torch when the interpreter exits aborts the process
        ("terminate called without an active exception"): hence the wait."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.stop_timeout_s)
            if self._thread.is_alive():
                LOGGER.warning("the mapping thread did not stop within %.0f s", self.stop_timeout_s)
                return
            self._thread = None
        self.core.take_inbox()
