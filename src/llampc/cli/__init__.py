"""Command-line interface: ``llampc <command>``; one module per command."""
