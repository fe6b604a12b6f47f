"""Orbax checkpoints of the train state.

Saves are atomic (written to a temporary directory renamed on completion), the last
``keep_last`` are kept, and restoring walks the steps from the newest down and takes the
first that restores completely, so a save killed midway leaves the previous checkpoint
usable. Only the train state is saved (trainable params, optimizer state, counters, PRNG
key); the frozen parameters are rebuilt from the model's weights at start-up.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Mapping

__all__ = ["Checkpointer", "check_resume"]


class Checkpointer:
    """Orbax ``CheckpointManager`` over ``directory``: atomic saves, last ``keep_last``
    kept; :meth:`restore_latest` takes the newest step that restores completely."""

    def __init__(self, directory: str | os.PathLike, keep_last: int = 3,
                 async_save: bool = False):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.directory = Path(directory).absolute()
        opts = ocp.CheckpointManagerOptions(max_to_keep=int(keep_last), create=True,
                                            enable_async_checkpointing=bool(async_save))
        self.manager = ocp.CheckpointManager(self.directory, options=opts)
        self.restore_errors: list[tuple[int, str]] = []

    def steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def save(self, step: int, state: Mapping, meta: Mapping) -> bool:
        """Write ``state`` (a pytree of arrays) and ``meta`` (JSON) as step ``step``;
        returns False if that step already exists."""
        ocp = self._ocp
        self.manager.reload()
        if int(step) in self.manager.all_steps():
            return False
        self.manager.save(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(dict(meta))),
            force=True)
        return True

    def restore(self, step: int, abstract_state: Mapping) -> tuple[dict, dict]:
        ocp = self._ocp
        r = self.manager.restore(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_state), meta=ocp.args.JsonRestore()))
        return r["state"], dict(r["meta"])

    def restore_latest(self, abstract_state: Mapping) -> tuple[dict, dict, int] | None:
        """``(state, meta, step)`` of the newest restorable step, or ``None`` if there is
        none. Steps that fail to restore (e.g. a save killed midway) are skipped with a
        warning and listed in ``restore_errors``."""
        self.manager.reload()
        for step in sorted(self.manager.all_steps(), reverse=True):
            try:
                state, meta = self.restore(step, abstract_state)
            except Exception as e:  # noqa: BLE001 - incomplete/corrupt step: try older
                msg = f"{type(e).__name__}: {str(e)[:300]}"
                self.restore_errors.append((step, msg))
                warnings.warn(f"checkpoint step {step} in {self.directory} is incomplete or "
                              f"unreadable ({msg}); trying an older one", RuntimeWarning)
                continue
            return state, meta, step
        return None

    def wait(self):
        self.manager.wait_until_finished()

    def close(self):
        self.manager.wait_until_finished()
        self.manager.close()


def check_resume(saved: dict, expected: dict, keys, step, directory, hint: str) -> None:
    """Refuse to resume from checkpoint ``step`` in ``directory`` when its metadata
    ``saved`` differs from this run's ``expected`` at any of ``keys`` (the ``ValueError``
    names the key, both values and ``hint``, e.g. ``"--no-resume"``)."""
    for k in keys:
        if saved.get(k) != expected[k]:
            raise ValueError(
                f"resume: checkpoint step {step} in {directory} was written "
                f"with {k}={saved.get(k)!r}, this run has {k}={expected[k]!r}; "
                f"use a fresh out_dir or {hint}")
