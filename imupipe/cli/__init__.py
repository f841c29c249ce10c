"""The command line: :mod:`.entry` is the console script, :mod:`.app` the Typer
application, and one module per command."""
