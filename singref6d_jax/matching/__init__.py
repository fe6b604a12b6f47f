"""Correspondence matchers and the padded match format they share."""
from singref6d_jax.matching.padded import Matches, empty_matches, pad_matches, matches_in_masks

__all__ = ["Matches", "empty_matches", "pad_matches", "matches_in_masks"]
