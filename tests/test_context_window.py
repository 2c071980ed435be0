"""The one rolling context window (tail_client/context.py) that tail-serve's sessions,
LocalPolicy and the client's session replay keep their steps in."""
from __future__ import annotations

import pytest

from tail_client.context import ContextWindow


def test_keeps_the_newest_steps_and_says_what_the_next_step_sees_behind_it():
    w = ContextWindow(3)
    assert w.behind() == [] and len(w) == 0
    for step in range(5):
        w.push(step)
    assert list(w) == [2, 3, 4] and w[0] == 2 and w[-1] == 4
    assert w.behind() == [3, 4]            # the next step takes the window's last place
    w.resize(2)
    assert list(w) == [3, 4] and w.behind() == [4]
    w.clear()
    assert not w and w.size == 2


def test_a_one_step_window_has_nothing_behind_and_sizes_are_checked():
    w = ContextWindow(1, [7, 8])
    assert list(w) == [8] and w.behind() == []
    with pytest.raises(ValueError):
        ContextWindow(-1)
