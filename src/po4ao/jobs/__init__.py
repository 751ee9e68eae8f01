"""Orchestration on top of the agent and the plants: what a user runs.

``main``           the main job (gain scan, integrator reference, PO4AO, summary) and ``po4ao.run(plant)``
``gain_scan``      the integrator gain scan (the best-gain baseline of one exact case)
``validate``       ``po4ao validate-sim``: the embedded simulator against OOPAO
``bench_sim``      simulator frames per second
``bench_train``    seconds per gradient step, grouped ensemble vs a loop over members
``bench_latency``  the paper's latency tables (Tables 3-4)
``export``         the trained policy as ONNX
"""
