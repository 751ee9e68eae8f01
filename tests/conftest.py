"""Shared test configuration.

The test systems are tiny (8x8 DM): torch's intra-op thread pool brings nothing there,
and on a loaded machine its spinning threads make the loops 10-40x slower.
"""

import torch

torch.set_num_threads(1)
