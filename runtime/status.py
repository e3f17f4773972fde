"""`Status`: every outcome a localization or a pose estimation reports, one enumeration.

A `str` Enum: `status == "ok"`, dict keys, `json.dumps` and f-strings see the bare strings, byte for byte.
"""

from __future__ import annotations

from enum import Enum


class Status(str, Enum):
    OK = "ok"  # the only localization
    NO_RETRIEVAL_MATCH = "no_retrieval_match"  # localizer: no map image retrieved (or none within the prior)
    TOO_FEW_MATCHES = "too_few_matches"  # localizer: fewer lifted correspondences than min_correspondences
    TOO_FEW_CORRESPONDENCES = "too_few_correspondences"  # pose: fewer usable points than a minimal sample
    DEGENERATE = "degenerate"  # pose: identical or collinear points
    NO_CONSENSUS = "no_consensus"  # pose: no hypothesis with min_inliers inliers
    LOW_INLIER_SUPPORT = "low_inlier_support"  # localizer: a pose below min_inliers / ratio / spread
    # localizer: a supported pose that looks away from the best-retrieved map image (max_retrieval_angle_deg)
    RETRIEVAL_DISAGREEMENT = "retrieval_disagreement"

    # str()/format() give the value on every Python (StrEnum is 3.11+)
    __str__ = str.__str__
    __format__ = str.__format__


# what `imloc.runtime.pose` returns and what the Localizer reports (it maps too_few_correspondences to too_few_matches)
POSE_STATUSES = (Status.OK, Status.TOO_FEW_CORRESPONDENCES, Status.DEGENERATE, Status.NO_CONSENSUS)
LOCALIZER_STATUSES = (Status.OK, Status.NO_RETRIEVAL_MATCH, Status.TOO_FEW_MATCHES, Status.DEGENERATE,
                      Status.NO_CONSENSUS, Status.LOW_INLIER_SUPPORT, Status.RETRIEVAL_DISAGREEMENT)
