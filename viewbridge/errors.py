"""The one base class of errors a user can fix (bad input, a setting, a missing file).

The CLI (`pipeline.cli.entry`) prints such an error's message on one line and exits 1; anything
else is a bug and shows its traceback. viewbridge/ and pipeline/ both derive their errors from it.
"""


class UserError(ValueError):
    """An input, setting or file the user can fix; the message names it and says what was expected."""
