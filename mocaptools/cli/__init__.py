"""The ``mocaptools`` command line: one module per command, loaded from entry points."""
