#!/usr/bin/env python
"""Train PointDSC (JAX/optax) on correspondence sets of our synthetic scenes (issue #30).

Usage: ``python scripts/train_pointdsc.py --make-data --train-pairs 1500 --val-pairs 200
--out runs/pointdsc`` (render the set, then train), ``--data runs/pointdsc/data.npz`` (train
on a saved set), ``--smoke`` (a tiny run without prepared data, seconds). ``--help`` lists
the settings; all logic lives in :mod:`singref6d_jax.train.registration` (``cli.main``).
"""
import sys

from singref6d_jax.train.registration.cli import main

if __name__ == "__main__":
    main(sys.argv[1:])
