"""Torch's thread count for processes that run one decision loop or one episode per core."""

from __future__ import annotations

import sys


def one_torch_thread() -> None:
    """Give a torch-backed planner (the learned predictor, the learned policies) one intra-op thread.

    For a benchmark, which runs one episode per worker process and one worker per core: with torch's default (a
    thread per core) in each worker, the threads of the workers wait on each other on the same cores
    (`deploy/results/predictive/README.md` measures it). Not for a mission's planners: they decide in bursts, and
    a second thread helps while the other core is free (there one thread raised the decision p95). A no-op when no
    planner imported torch.
    """
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != 1:
        torch.set_num_threads(1)
