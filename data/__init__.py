"""Artefact I/O and shared types.

``nmpc.data.dataset`` is the one module that reads and writes Parquet datasets,
``nmpc.data.runlog`` the one that reads and writes MCAP run logs,
``nmpc.data.artefact`` holds atomic writes and hashing. The folders
``datasets/ models/ runs/ reports/`` beside this file are the default output
locations of the stages (git-ignored).
"""
