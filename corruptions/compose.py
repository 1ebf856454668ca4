"""Composition of corruptions and the stateful wrapper for temporal ones.

* :func:`compose` turns an ordered list of corruptions into one corruption (severities tied: every
  part runs at the composite's level). Each part keeps its own seed family, so a composite reuses
  exactly the draws of its parts (``night_rain`` at level s has the same rain streaks as ``rain``).
* Temporal corruptions (frozen frame, camera / radar latency) need previous frames. They receive
  them as ``history`` (previous *clean* frames, most recent first). Inside a composite, a part that
  reads history sees the history frames already passed through the parts before it (lazily, only
  the frames it actually reads), so "night + frozen_frame" freezes a night image.
* :class:`corruptions.stream.CorruptionStream` keeps that history over a stream of frames; it is
  the one way both the open-loop sweep and the closed loop run a corruption over a drive.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

from bevcontract import SensorFrame

from .base import Context, Corruption, CorruptionError


class _PrefixedHistory(Sequence[SensorFrame]):
    """History frames passed (lazily, cached) through the composite parts before a given part."""

    def __init__(
        self, history: Sequence[SensorFrame], parts: Sequence[Corruption], severity: int, seed: int
    ):
        self._history = history
        self._parts = tuple(parts)
        self._severity = severity
        self._seed = seed
        self._cache: dict[int, SensorFrame] = {}

    def __len__(self) -> int:
        return len(self._history)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if i not in self._cache:
            f = self._history[i]
            older = self._history[i + 1 :]
            for p in self._parts:
                f = p.fn(f, self._severity, Context(seed=self._seed, history=older))
            self._cache[i] = f
        return self._cache[i]

    def __iter__(self) -> Iterator[SensorFrame]:
        return (self[i] for i in range(len(self)))


def compose(
    parts: Sequence[Corruption], name: str | None = None, description: str | None = None
) -> Corruption:
    """One corruption applying ``parts`` in the given order at the same severity.

    Valid severities are those common to all parts; the composite is graded if any part is.
    """
    parts = tuple(parts)
    if not parts:
        raise CorruptionError("a composite needs at least one corruption")
    sev = tuple(s for s in parts[0].severities if all(s in p.severities for p in parts))
    if not sev:
        raise CorruptionError(f"no common severity among {[p.name for p in parts]}")
    label = name or "+".join(p.name for p in parts)

    def fn(frame: SensorFrame, severity: int, ctx: Context) -> SensorFrame:
        for i, p in enumerate(parts):
            hist = ctx.history
            if p.needs_history and i > 0 and len(hist):
                hist = _PrefixedHistory(hist, parts[:i], severity, ctx.seed)
            frame = p.fn(frame, severity, Context(seed=ctx.seed, history=hist))
        return frame

    groups = {p.group for p in parts}
    return Corruption(
        name=label,
        group="combined" if len(groups) > 1 or len(parts) > 1 else parts[0].group,
        description=description or " then ".join(p.name for p in parts),
        simulates=" + ".join(p.simulates for p in parts),
        fn=fn,
        severities=sev,
        stage=min(p.stage for p in parts),
        graded=any(p.graded for p in parts),
        needs_history=any(p.needs_history for p in parts),
        anchor="composite of " + ", ".join(p.name for p in parts),
    )
