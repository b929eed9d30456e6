"""The `rcs` command-line tool and the offline tooling (recording, analysis, training)."""
