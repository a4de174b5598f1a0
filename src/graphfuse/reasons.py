"""Why a message is set aside: one phrase per reason, used by every estimator that sets it aside and by the
checker that predicts it, so a user can grep one line from `graphfuse check` in an estimator's diagnostics."""
from __future__ import annotations

NONFINITE = "NaN or infinite value"
NEGATIVE_VARIANCE = "negative variance"
NOT_PSD = "covariance not positive semi-definite"
BAD_QUATERNION = "invalid (all-zero or non-finite) orientation quaternion"
STAMP_BACKWARDS = "header stamp older than an earlier message's (stamps going backwards)"
CLOCK_JUMP = "header stamp far from the topic's usual stamp-to-receive lag (a jumped clock)"


def first(mask) -> str:
    """'first: message i' for the first True of a per-message mask."""
    import numpy as np
    return f"first: message {int(np.flatnonzero(mask)[0])}"
