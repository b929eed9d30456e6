"""Sub-commands of `rcs`, one module each (discovered by tools.cli)."""
