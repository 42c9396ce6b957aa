"""rlhf.commands: one module per `rlhf` command (a typed config and one ``train_<stage>``/``run_<x>``).

Commands stand on the library modules of :mod:`rlhf` (models, sequence, data, pairs, rollout, sampling, scorers,
reward_model, evaluation, adapters, engine, tasks) and never import one another; the pipeline, which composes them, is the one
exception. Re-exports nothing, so importing a command loads only what that command needs.
"""
