"""The device options of the inference entry points (``scripts/evaluate.py``,
``singref6d pose``), without importing JAX: ``--devices N|all`` (:func:`parse_devices`) and
the ``--distributed`` group (:func:`add_device_args`), the settings of training's
``--runtime.distributed``. The mesh itself: :mod:`singref6d_jax.sharding`."""

from __future__ import annotations

__all__ = ["parse_devices", "add_device_args", "setup_devices"]


def parse_devices(devices, flag: str = "--devices") -> int:
    """``"all"`` / ``None`` -> 0 (all devices); a positive int (or its text) -> itself.
    Raises ``ValueError`` naming ``flag``."""
    if devices is None or (isinstance(devices, str) and devices.strip().lower() == "all"):
        return 0
    try:
        n = int(devices)
    except (TypeError, ValueError):
        raise ValueError(f"{flag}: got {devices!r}, expected a positive number of devices "
                         "or 'all'") from None
    if n < 1 or isinstance(devices, bool):
        raise ValueError(f"{flag}: got {devices!r}, expected a positive number of devices "
                         "or 'all'")
    return n


def add_device_args(p, devices_help: str) -> None:
    """``--devices`` and the ``--distributed`` group on the argparse parser ``p``."""
    p.add_argument("--devices", default=None, metavar="N|all", help=devices_help)
    g = p.add_argument_group("several processes (jax.distributed)")
    g.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize: each process runs the rows of its "
                        "devices, process 0 writes the outputs (implies --devices all)")
    g.add_argument("--coordinator-address", default="", metavar="HOST:PORT",
                   help="the coordinator (process 0) address (default: auto-detect)")
    g.add_argument("--num-processes", type=int, default=0,
                   help="number of processes (default: auto-detect)")
    g.add_argument("--process-id", type=int, default=-1,
                   help="this process's id (default: auto-detect)")


def setup_devices(args):
    """The ``devices`` of parsed ``args`` (``None``: JAX's default device), after
    ``jax.distributed.initialize`` when ``--distributed`` (then all devices unless
    ``--devices`` says otherwise). A bad ``--devices`` fails before JAX is imported."""
    devices = args.devices
    if devices is not None:
        parse_devices(devices)
    if args.distributed:
        from singref6d_jax.sharding import initialize_distributed

        initialize_distributed(args.coordinator_address, args.num_processes, args.process_id)
        devices = "all" if devices is None else devices
    return devices
