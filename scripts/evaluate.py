"""SingRef6D-JAX evaluation: BOP metrics (AR, VSD, MSSD, MSPD, ADD) over query/reference pairs.

Runs out of the box on rendered pairs: ``python scripts/evaluate.py --dataset synthetic``.
See :mod:`singref6d_jax.evaluate` for the datasets, the outputs and the viewpoint-gap preset
(``--preset viewpoint-gap``).
"""
from singref6d_jax.evaluate import main

if __name__ == "__main__":
    main()
