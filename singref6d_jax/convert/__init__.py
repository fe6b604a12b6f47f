"""Checkpoint conversion: official PyTorch / Hugging Face / kornia weights -> our param trees."""
