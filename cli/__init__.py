"""The ``pcal`` command line: thin Typer wrappers over the ``pcal`` library."""
