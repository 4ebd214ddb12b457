"""The project's own exceptions: what a user can get wrong, said in their words.

A `PredcompError` reaching the CLI is printed as its message (no traceback) and
exits with its `exit_code`. Anything else reaching the CLI is a bug and is raised.
"""

from __future__ import annotations


class PredcompError(Exception):
    """Base of every error the CLI reports to the user as a plain message."""

    exit_code = 1


class UsageError(PredcompError):
    """Bad input from the user: file, option or parameter (exit 2)."""

    exit_code = 2


class ScenarioError(UsageError):
    """One or more problems in scenario files; each problem is one line.

    Parameters
    ----------
    problems
        Lines of the form ``"path: dotted.key: what is wrong"``.
    """

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))


class NetBuildError(PredcompError):
    """netconvert failed or is missing."""


class SumoError(PredcompError):
    """SUMO (libsumo or TraCI) reported an error or returned invalid data."""


class VehicleFileError(ScenarioError):
    """One or more problems in a vehicle file (`predcomp.vehicle.vehicle_file`); exit 2.

    Lines read ``"my_car.toml: tyre.lat_shape_c: must be < 2, got 2.5"``; a
    `ScenarioError`, so code that reports scenario problems reports these too.
    """
