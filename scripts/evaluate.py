"""SingRef6D-JAX evaluation: BOP metrics (AR, VSD, MSSD, MSPD, ADD) over query/reference pairs.

Runs out of the box on rendered pairs: ``python scripts/evaluate.py --dataset synthetic``.
See :mod:`singref6d_jax.evaluate` for the datasets, the outputs and the viewpoint-gap preset
(``--preset viewpoint-gap``).
"""
from singref6d_jax.evaluate import main

if __name__ == "__main__":
    import sys

    try:
        main()
    except (ValueError, FileNotFoundError) as e:     # bad input: its message, exit 2
        print(f"evaluate.py: error: {e}", file=sys.stderr)
        sys.exit(2)
