#!/usr/bin/env python
"""Fine-tune SingRef6D's token scalers on RGB-D data (frozen Depth-Anything-V2).

Usage: ``python scripts/train.py --dataset bop --data-root /data/tyol --out-dir runs/tyol``
(every ``TrainConfig`` field is a flag; ``--help`` lists them). All logic lives in
:mod:`singref6d_jax.train`.
"""
import sys

from singref6d_jax.train import main

if __name__ == "__main__":
    main(sys.argv[1:])
