"""Convert official PyTorch checkpoints to SingRef6D-JAX param files (.npz + .json).

  python scripts/convert_weights.py depth --src depth_anything_v2_vits.pth --out dav2_vits.npz
  python scripts/convert_weights.py loftr --src outdoor_ds.ckpt --out loftr_outdoor.npz

Run `python scripts/convert_weights.py {depth,loftr} --help` for each converter's options.
`singref6d weights convert FILE [--kind K] [--out OUT.npz]` does the same with the options
taken from the file name; `singref6d weights fetch NAME` downloads and converts a named one.
"""
import sys


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    kinds = ("depth", "loftr")
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if argv else 2
    kind, rest = argv[0], argv[1:]
    if kind == "depth":
        from singref6d_jax.convert.depth import main as run
    elif kind == "loftr":
        from singref6d_jax.convert.loftr import main as run
    else:
        print(f"convert_weights.py: got model kind {kind!r}, expected one of {kinds}",
              file=sys.stderr)
        return 2
    return run(rest)


if __name__ == "__main__":
    sys.exit(main())
