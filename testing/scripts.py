"""Running a file of ``scripts/`` as a program inside the test process (an interpreter start
with JAX costs seconds; the script's ``if __name__ == "__main__"`` block still runs)."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def run_as_program(name: str, argv: list, monkeypatch):
    """Run ``scripts/NAME`` as ``__main__`` with ``sys.argv = [path, *argv]`` (restored by
    ``monkeypatch``). Returns its exit status: ``SystemExit``'s code, or ``None`` when it
    returned without one. Any other exception propagates."""
    path = SCRIPTS / name
    monkeypatch.setattr(sys, "argv", [str(path), *map(str, argv)])
    try:
        runpy.run_path(str(path), run_name="__main__")
    except SystemExit as e:
        return e.code
    return None
