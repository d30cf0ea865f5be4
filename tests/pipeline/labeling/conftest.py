"""Labelling tests run torch single-threaded: on a loaded 2-core machine, 2 intra-op threads spin against
each other and make the tiny model 10-100x slower (measured: 0.9 s vs 18 s for test_infer)."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def _torch_one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
