from __future__ import annotations

import numpy as np
import pytest

from toolsight.suppression import greedy_keep


def test_a_kept_item_suppresses_its_close_followers_only() -> None:
    # 0 ~ 1, 1 ~ 2, 3 alone: 0 keeps 1 out; 2 stays (its only close item, 1, was removed)
    close = np.eye(4, dtype=bool)
    for i, j in [(0, 1), (1, 2)]:
        close[i, j] = close[j, i] = True
    assert greedy_keep(close).tolist() == [0, 2, 3]


def test_nothing_close_keeps_everything_and_empty_is_empty() -> None:
    assert greedy_keep(np.eye(3, dtype=bool)).tolist() == [0, 1, 2]
    assert greedy_keep(np.zeros((0, 0), bool)).tolist() == []


def test_a_non_square_matrix_is_refused() -> None:
    with pytest.raises(ValueError, match="square"):
        greedy_keep(np.zeros((2, 3), bool))
