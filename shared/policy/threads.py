"""Torch's thread count for processes that run one decision loop or one episode per core."""

from __future__ import annotations

import sys


def one_torch_thread() -> None:
    """Give a torch-backed planner (the learned predictor, the learned policies) one intra-op thread.

    A benchmark runs one episode per worker process and a mission one planner process per drone; with torch's
    default (a thread per core) in each of them, the threads of several processes wait on each other on the same
    cores (`deploy/results/predictive/README.md` measures it). A no-op when no planner imported torch.
    """
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != 1:
        torch.set_num_threads(1)
