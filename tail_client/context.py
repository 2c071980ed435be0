"""The rolling context window: the last `size` steps of an episode, oldest first.

The base decodes each step from the fused tokens of at most `PolicyConfig.context` steps,
the new one included. tail-serve's sessions (frames and tokens), the in-process
`LocalPolicy` (tokens) and the client's `PolicySession` (the frames it replays to rebuild a
session on a restarted server) all keep their steps in one of these, so the three agree on
what a step sees behind it.
"""
from __future__ import annotations

from collections import deque
from typing import Any, Iterable, Iterator


class ContextWindow:
    """At most `size` items, oldest first; pushing past `size` drops the oldest."""

    def __init__(self, size: int, items: Iterable[Any] = ()):
        if size < 0:
            raise ValueError(f"a context window holds >= 0 steps, got {size}")
        self._items: deque = deque(items, maxlen=size)

    @property
    def size(self) -> int:
        return self._items.maxlen

    def push(self, item: Any) -> None:
        self._items.append(item)

    def clear(self) -> None:
        self._items.clear()

    def resize(self, size: int) -> None:
        """Hold `size` steps from now on, keeping the newest of those held."""
        if size < 0:
            raise ValueError(f"a context window holds >= 0 steps, got {size}")
        self._items = deque(self._items, maxlen=size)

    def behind(self) -> list[Any]:
        """What the next step sees behind it: the newest size - 1 items (the new step takes
        the last place of the window)."""
        keep = self.size - 1
        return list(self._items)[-keep:] if keep > 0 else []

    def __len__(self) -> int:
        return len(self._items)

    def __iter__(self) -> Iterator[Any]:
        return iter(self._items)

    def __getitem__(self, index: int) -> Any:
        return self._items[index]
