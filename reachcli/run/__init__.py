"""The running of the method: stages, the stage graph and its runner, files, checkpoints and artifacts, the cluster
(torchrun ranks, slurm), signals, progress and memory, reports and plots.

It imports :mod:`reachcli.method` and binds its machinery into the method's
:class:`reachcli.method.context.RunContext` (:func:`reachcli.run.stages.common.run_context`); the method never
imports it.
"""
