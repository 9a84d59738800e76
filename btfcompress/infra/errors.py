"""The project's exception and warning types.

Every error a user can cause (bad file, bad option, ill-posed fit) is a
:class:`BtfError`. Its message is one line that names the file or field and
says what was expected; the CLI prints exactly that line.
"""


class BtfError(ValueError):
    """A user-facing error with a one-line message."""


class HorizonWarning(UserWarning):
    """A light direction below the horizon was clamped onto it."""


#: Above this condition number (no ridge) a least-squares fit warns
#: (:class:`IllConditionedWarning`) that its high orders are unreliable.
WARN_CONDITION = 1e8


class IllConditionedWarning(UserWarning):
    """A least-squares fit is ill-conditioned; its high-order terms are unreliable."""


class CodingLossWarning(UserWarning):
    """Quantisation or coding costs more PSNR than the threshold against the unquantised model."""


class CaptureWarning(UserWarning):
    """A capture had a quirk the reader resolved (the message says what it used)."""
