"""The registration back-ends of the pose stage and the one rule that picks one from the
command-line options.

``singref6d pose``, ``singref6d demo`` and ``scripts/evaluate.py`` all take
``--registration {ransac,pointdsc}`` and ``--pointdsc-weights``; :func:`resolve_registration`
is what each of them applies, before any weights are read. No JAX import here, so a
command line can check its options before it loads anything.
"""

from __future__ import annotations

__all__ = ["REGISTRATIONS", "resolve_registration", "add_registration_args",
           "registration_from_args"]

# the robust registration of the matches: our weighted-Procrustes RANSAC, or the paper's
# learned PointDSC (singref6d_jax.models.pointdsc)
REGISTRATIONS = ("ransac", "pointdsc")


def resolve_registration(registration: str | None, pointdsc_weights) -> str:
    """The registration that ``--registration`` / ``--pointdsc-weights`` ask for.

    If ``registration`` is ``None`` (the option was not given), the answer is ``"pointdsc"``
    when PointDSC weights are given and ``"ransac"`` otherwise. Raises ``ValueError``, in
    the options' words, for a name outside :data:`REGISTRATIONS`, for ``pointdsc`` without
    weights, and for weights with any other registration (a contradiction is not ignored).
    """
    if registration is None:
        return "pointdsc" if pointdsc_weights is not None else "ransac"
    if registration not in REGISTRATIONS:
        raise ValueError(f"--registration: got {registration!r}, expected one of "
                         f"{REGISTRATIONS}")
    if registration == "pointdsc" and pointdsc_weights is None:
        raise ValueError("--registration pointdsc: needs --pointdsc-weights (a converted .npz, "
                         "an official model_best.pkl or a name such as pointdsc-3dmatch)")
    if registration != "pointdsc" and pointdsc_weights is not None:
        raise ValueError(f"--pointdsc-weights: given with --registration {registration}, "
                         "expected --registration pointdsc (or no --pointdsc-weights)")
    return registration


def add_registration_args(p):
    """``--registration {ransac,pointdsc}`` and ``--pointdsc-weights WEIGHTS`` on the
    ``argparse`` parser ``p`` (``singref6d pose``, ``singref6d demo`` / ``scripts/demo.py``);
    :func:`registration_from_args` reads them."""
    p.add_argument("--registration", default=None, choices=("ransac", "pointdsc"),
                   help="robust registration of the matches: ransac (weighted-Procrustes "
                        "RANSAC) or pointdsc (the paper's learned PointDSC, needs "
                        "--pointdsc-weights; its refined pose and best seeds join "
                        "RANSAC's hypotheses in the dense verification); default: "
                        "pointdsc when --pointdsc-weights is given, else ransac")
    p.add_argument("--pointdsc-weights", default=None, metavar="WEIGHTS",
                   help="PointDSC weights: a converted or trained .npz, an official "
                        "model_best.pkl (its config.json beside it) or a name from "
                        "'singref6d weights list' (pointdsc-3dmatch, pointdsc-kitti); "
                        "implies --registration pointdsc")


def registration_from_args(args) -> str:
    """:func:`resolve_registration` of parsed options (``args.registration`` /
    ``args.pointdsc_weights``; a missing attribute counts as not given)."""
    return resolve_registration(getattr(args, "registration", None),
                                getattr(args, "pointdsc_weights", None))
