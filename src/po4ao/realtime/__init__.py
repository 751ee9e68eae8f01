"""Real-time PO4AO: training in parallel with control, hot-swapped weights, latency, safety.

See docs/realtime.md.  Modules:

``slot``       shared-memory versioned weight slot (double buffer + seqlock)
``worker``     the training worker (thread or spawned process) on shared replay buffers
``inference``  the fast policy controller (in-place swaps, TorchScript / compile / CUDA graphs)
``safety``     weight checks at swap time and the divergence guard
``timing``     per-frame latency recorder and real-time pacing
``agent``      :class:`RealtimeAgent`, PO4AO with all of the above
``bench``      ``po4ao bench latency``
``export``     ``po4ao export-onnx``
"""
