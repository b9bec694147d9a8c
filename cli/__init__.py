"""The ``superfusion`` command."""
