"""PO4AO's Algorithm 1 (:class:`PO4AOAgent`) and what it runs on.

``agent``      :class:`PO4AOAgent`: warm-up, pre-training, episodes (swap -> control -> train)
``training``   training behind one interface: ``sync``, ``thread``, ``process`` workers
``slot``       the one versioned weight slot (double buffer + seqlock, shareable across processes)
``inference``  the policy controller (in-place swaps, TorchScript / compile / CUDA graphs)
``safety``     weight checks at swap time and the divergence guard (hooks of the episode)
``timing``     per-frame latency stamper and real-time pacing (hooks of the episode)

See docs/realtime.md.
"""

from .agent import PO4AOAgent

__all__ = ["PO4AOAgent"]
