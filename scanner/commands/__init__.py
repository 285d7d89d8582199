"""Sub-commands of the ``scanner`` tool (see scanner.cli)."""
