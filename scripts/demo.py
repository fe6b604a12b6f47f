"""SingRef6D-JAX demo: estimate a 6D pose on a synthetic pair (see singref6d_jax.demo)."""
import argparse

from singref6d_jax.demo import add_demo_args, run_demo_args


def main(argv=None):
    args = add_demo_args(argparse.ArgumentParser(description=__doc__)).parse_args(argv)
    run_demo_args(args)


if __name__ == "__main__":
    import sys

    try:
        main()
    except (ValueError, FileNotFoundError) as e:     # bad input: its message, exit 2
        print(f"demo.py: error: {e}", file=sys.stderr)
        sys.exit(2)
