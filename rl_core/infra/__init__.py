"""rl_core.infra: the plumbing both applications share (not math).

``config`` (typed config fields, validation helpers, ``UserError``), ``runs`` (output directories,
config files, metrics logs, manifests, stop signals). The LM stages (``rlhf``) and the Gymnasium
application (``rl_core.control``) stand on these; the math modules of ``rl_core`` never import them.
"""
