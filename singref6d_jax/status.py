"""Why a pair's pose is (in)valid: one int code per pair under ``jit``, names on the host.

Every pose the pipeline returns carries a ``status`` (``int32``, one per pair). ``OK`` is the
only code with ``valid=True``; every other code names the first stage that failed, in
pipeline order, so a failed pair tells the user where to look:

=========================  =====================================================================
``ok``                     a verified pose
``empty_mask``             the query or reference mask has no pixel
``crop_outside_image``     the ROI crop holds no in-image pixel of the mask (nothing to match)
``no_depth_at_matches``    matches exist but fewer than 3 have valid depth on both sides
``too_few_matches``        fewer than 3 valid matches
``no_consensus``           no hypothesis gathers enough inliers (count and fraction)
``degenerate_inliers``     the inliers lie on a line or a tiny patch (rotation unobservable)
``rejected_by_verification``  the dense check (masks, depth, free space) rejects the best pose
``mask_too_small``         a mask has fewer pixels than ``PipelineConfig.min_mask_pixels``
                           (too small an object to carry a pose; checked after ``empty_mask``)
=========================  =====================================================================

Codes are stable: a new code is appended, never inserted, so stored results keep their meaning.
"""

from __future__ import annotations

import numpy as np

__all__ = ["OK", "EMPTY_MASK", "CROP_OUTSIDE_IMAGE", "NO_DEPTH_AT_MATCHES", "TOO_FEW_MATCHES",
           "NO_CONSENSUS", "DEGENERATE_INLIERS", "REJECTED_BY_VERIFICATION", "MASK_TOO_SMALL",
           "STATUS_NAMES",
           "status_name", "status_names"]

OK = 0
EMPTY_MASK = 1
CROP_OUTSIDE_IMAGE = 2
NO_DEPTH_AT_MATCHES = 3
TOO_FEW_MATCHES = 4
NO_CONSENSUS = 5
DEGENERATE_INLIERS = 6
REJECTED_BY_VERIFICATION = 7
MASK_TOO_SMALL = 8

STATUS_NAMES = ("ok", "empty_mask", "crop_outside_image", "no_depth_at_matches",
                "too_few_matches", "no_consensus", "degenerate_inliers",
                "rejected_by_verification", "mask_too_small")


def status_name(code) -> str:
    """Name of one status code (``ValueError`` for an unknown code)."""
    c = int(code)
    if not 0 <= c < len(STATUS_NAMES):
        raise ValueError(f"status: got code {c}, expected 0..{len(STATUS_NAMES) - 1}")
    return STATUS_NAMES[c]


def status_names(codes) -> list[str]:
    """Names of an array of status codes, flattened in C order."""
    return [status_name(c) for c in np.asarray(codes).ravel()]
