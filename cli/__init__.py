"""The ``nmpc`` command line: thin adapters over the library stages."""
