"""The one way a corruption reaches perception: a transform of the frame stream.

Both loops use it. The open-loop sweep (``python -m bevcar.robustness``) keeps one stream per
(corruption, severity) run over the evaluation frames; the closed loop (``sim.closedloop.env``)
gets one from the job that assembles the episode and passes every rendered frame through it before
perception. Same frames in, same corrupted frames out, whichever loop feeds them.

A stream owns the temporal state a corruption needs: the previous *clean* frames of the current
scene, **most recent first** (``history[0]`` is the previous frame), up to ``max_history`` of
them. The default (32) covers the longest lag of the catalog (1.0 s at severity 5) at the closed
loop's 10 Hz and at nuScenes' 2 Hz keyframes alike. The history is cleared when the scene changes
(``meta['scene']``) or time does not advance.

Example::

    >>> from corruptions import get_corruption
    >>> from corruptions.stream import CorruptionStream
    >>> stream = CorruptionStream(get_corruption("frozen_frame"), severity=2, seed=0)
    >>> corrupted = [stream(f) for f in frames]       # doctest: +SKIP
"""

from __future__ import annotations

from collections import deque

from bevcontract import SensorFrame

from .base import Corruption, CorruptionError, check_seed, check_severity, scene_key

#: Clean frames kept per stream: >= 1.0 s (the longest lag of the catalog) at 10 Hz and at 2 Hz.
DEFAULT_MAX_HISTORY = 32


class CorruptionStream:
    """Apply ``corruption`` at ``severity`` to frames in time order, feeding it the previous clean
    frames of the same scene (most recent first).

    ``stream(frame)`` corrupts a frame and remembers the clean one; ``stream.push(frame)``
    remembers a frame without corrupting it (frames a shard skips, or steps between perception
    keyframes whose sensors were rendered). For a corruption without temporal state the result
    equals calling the corruption frame by frame.
    """

    def __init__(
        self, corruption: Corruption, severity: int, seed: int = 0, max_history: int = DEFAULT_MAX_HISTORY
    ) -> None:
        if not isinstance(corruption, Corruption):
            raise CorruptionError(
                f"CorruptionStream needs a Corruption (corruptions.get_corruption(name)), got {type(corruption).__name__}"
            )
        check_severity(corruption, severity)
        check_seed(seed)
        if int(max_history) < 1:
            raise CorruptionError(f"max_history must be >= 1, got {max_history!r}")
        self.corruption = corruption
        self.severity = int(severity)
        self.seed = int(seed)
        self._history: deque[SensorFrame] = deque(maxlen=int(max_history))

    @property
    def history(self) -> tuple[SensorFrame, ...]:
        """The clean frames the next call will see, most recent first."""
        return tuple(self._history)

    def reset(self) -> None:
        """Forget the history (a new episode or scene)."""
        self._history.clear()

    def _start_of_scene(self, frame: SensorFrame) -> None:
        if not self._history:
            return
        last = self._history[0]
        new_scene = scene_key(last) != scene_key(frame) and not scene_key(frame).startswith("frame:")
        if new_scene or last.timestamp_us >= frame.timestamp_us:
            self.reset()

    def push(self, frame: SensorFrame) -> None:
        """Remember a clean frame without corrupting it."""
        self._start_of_scene(frame)
        self._history.appendleft(frame)

    def __call__(self, frame: SensorFrame) -> SensorFrame:
        self._start_of_scene(frame)
        out = self.corruption(frame, self.severity, seed=self.seed, history=tuple(self._history))
        self._history.appendleft(frame)
        return out

    def __repr__(self) -> str:
        return f"CorruptionStream({self.corruption.name!r}, severity={self.severity}, seed={self.seed})"
