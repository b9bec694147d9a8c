"""Project exception types: one per failure kind, each naming the bad input.

The service maps ``InputError`` (and subclasses) to HTTP 4xx; everything else is a bug
or an operator problem (missing model, missing dataset files).
"""
from __future__ import annotations


class SuperfusionError(Exception):
    """Base class of every error this project raises on purpose."""


class InputError(SuperfusionError, ValueError):
    """A user-supplied value is malformed. ``field`` names it, ``expected`` says what fits."""

    def __init__(self, field: str, expected: str, got: str | None = None):
        self.field = field
        self.expected = expected
        self.got = got
        msg = f"{field}: expected {expected}"
        if got is not None:
            msg += f", got {got}"
        super().__init__(msg)


class TooLargeError(InputError):
    """An input over a size limit (the service answers 413)."""


class CalibrationError(InputError):
    """A calibration is malformed or singular."""


class DatasetError(SuperfusionError):
    """A dataset file, table or token is missing or inconsistent (names the path or token)."""


class ModelError(SuperfusionError):
    """A model file is missing, unreadable, or its metadata does not fit this runtime."""


class ConfigError(SuperfusionError, ValueError):
    """A configuration value is unknown or inconsistent."""


class MissingExtraError(InputError):
    """An optional dependency is not installed: ``module`` cannot be imported and the
    ``extra`` of the distribution (``pip install 'superfusion[extra]'``) brings it.
    ``field`` names the option that asked for it (e.g. ``--engine``), when one did."""

    def __init__(self, module: str, extra: str, field: str | None = None):
        self.module = module
        self.extra = extra
        self.install = f"pip install 'superfusion[{extra}]'"
        what = f"{field} needs" if field else "needs"
        self.line = f"{what} the '{extra}' extra (missing module '{module}'): {self.install}"
        super().__init__(field or "extra", f"the '{extra}' extra installed ({self.install})",
                         f"missing module '{module}'")
        self.args = (self.line,)

    def __str__(self) -> str:
        return self.line
