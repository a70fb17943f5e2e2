"""Frame windows on a record: which latest frames have all their past frames and their target valid."""

from __future__ import annotations

import numpy as np

from stgpao.lags import evaluable_frames, stack_history


def test_a_dropped_frame_removes_every_window_that_uses_it() -> None:
    ok = np.ones(10, dtype=bool)
    ok[5] = False
    # lags (0, 2), delay 1: k needs k, k-2 and k+1 valid, 2 <= k <= 8
    frames = evaluable_frames(ok, (0, 2), 1, 0, 10)
    assert frames.tolist() == [2, 3, 6, 8]


def test_an_empty_range_gives_no_frames() -> None:
    assert evaluable_frames(np.ones(3, dtype=bool), (0, 1, 2), 2, 0, 3).size == 0


def test_stack_history_puts_the_frames_in_lags_order() -> None:
    slopes = np.arange(12.0).reshape(6, 2)  # frame k holds [2k, 2k+1]
    x = stack_history(slopes, (0, 3), np.array([3, 5]))
    assert x.tolist() == [[6, 7, 0, 1], [10, 11, 4, 5]]


def test_the_old_import_paths_still_work() -> None:
    from stgpao.endtoend.open_loop import stack_history as old_stack
    from stgpao.experiments.evaluate import evaluable_frames as old_frames

    assert old_stack is stack_history and old_frames is evaluable_frames
