"""Subcommands of the ``sphtau`` CLI (one module each; see sphtau.cli)."""
