"""rl_core.infra: the plumbing both applications share (not math).

``config`` (typed config fields, validation helpers, ``UserError``), ``runs`` (output directories,
config files, metrics logs, manifests, stop signals), ``checkpoint`` (atomic, verified, rotating checkpoint
directories and their discovery on resume), ``guard`` (the non-finite guard). The LM stages (``rlhf``) and the Gymnasium
application (``rl_core.control``) stand on these; the math modules of ``rl_core`` never import them.
"""
