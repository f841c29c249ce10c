"""The ``imupipe`` command line (Typer): one module per command."""
