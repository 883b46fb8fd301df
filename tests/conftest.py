"""Workspace-wide test settings."""

import os

# Under pytest-xdist every worker would start torch with one thread per core: with two workers on two
# cores that is twice the threads the machine has, and torch's spinning threads then slow each other
# down many times over. One core's share of threads per worker.
if os.environ.get("PYTEST_XDIST_WORKER"):
    import torch

    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    torch.set_num_threads(max(1, (os.cpu_count() or 1) // workers))
