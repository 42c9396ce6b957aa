"""The `rlhf` command-line interface."""
