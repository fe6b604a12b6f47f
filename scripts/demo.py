"""SingRef6D-JAX demo: estimate a 6D pose on a synthetic pair (see singref6d_jax.demo)."""
import argparse

from singref6d_jax.demo import add_demo_args, run_demo


def main(argv=None):
    args = add_demo_args(argparse.ArgumentParser(description=__doc__)).parse_args(argv)
    run_demo(args.out, args.object, args.axis, args.angle, args.seed, tuple(args.size),
             args.hypotheses, args.threshold)


if __name__ == "__main__":
    main()
