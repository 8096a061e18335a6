"""The method: what the numbers are, whoever runs them.

The value network and its losses, the one training loop and the CBF baseline, MPC, bootstrap and policy labels,
rollouts, the grid and decomposed ground truth, verification and its certificate, the safety filter. These modules
take tensors, config sections and a :class:`reachcli.method.context.RunContext` (ranks, progress, checkpoints,
signals: one quiet process by default) and import nothing of :mod:`reachcli.run`, the layer that runs them
(tests/test_layout.py holds them to it).
"""
