"""Keypoints from a mask and a vector field: the single-object priors (thesis §3.4), RANSAC voting with the
Eq. 2.3/2.4 mean and covariance, its stages, and the slow reference twin."""
from .naive import ransac_voting_naive
from .priors import enforce_detection, unimodal_mask
from .pixels import VotePixels
from .ransac import VotingResult, check_mask_and_field, ransac_voting
from .stages import (BACKENDS, check_backend, cone_planes, count_inliers, count_with_planes,
                     draw_hypotheses, hypothesis_distribution, inlier_mask, refine_keypoints, refine_with_planes,
                     sample_pixels)

__all__ = ["BACKENDS", "VotePixels", "VotingResult", "check_backend", "check_mask_and_field", "cone_planes",
           "count_inliers", "count_with_planes", "draw_hypotheses", "enforce_detection", "hypothesis_distribution",
           "inlier_mask", "ransac_voting", "ransac_voting_naive", "refine_keypoints", "refine_with_planes",
           "sample_pixels", "unimodal_mask"]
