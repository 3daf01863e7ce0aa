"""nmpc-arm: adaptive neuro-NMPC of a redundant 4-DOF robot arm.

Sub-packages: :mod:`nmpc.plant_fmu` (the FMU plant), :mod:`nmpc.controller`
(prediction model, learner, NMPC), :mod:`nmpc.workflows` (workflow config),
:mod:`nmpc.data` (Parquet / MCAP I/O and shared types), :mod:`nmpc.cli`.
"""

__version__ = "0.1.0"


class NmpcError(Exception):
    """A user-facing error: bad input, a refused artefact, an impossible request.

    The CLI prints ``str(err)`` as one line and exits with code 2; library code
    raises it (or a subclass) instead of letting a traceback reach the user.
    """


__all__ = ["NmpcError", "__version__"]
