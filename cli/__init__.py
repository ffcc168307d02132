"""The ``dynagrasp`` command line: thin Typer commands over the library."""
