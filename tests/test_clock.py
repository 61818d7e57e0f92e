"""What a process that ticks at a fixed rate asks of the interpreter before its loop (swarmshape/clock.py)."""

from __future__ import annotations

import subprocess
import sys

CODE = """
import gc, time
import swarmshape.agent.process
from swarmshape.clock import freeze_startup_objects
tracked = len(gc.get_objects())
freeze_startup_objects()
print(tracked, gc.get_freeze_count(), len(gc.get_objects()))
"""


def test_a_loop_starts_with_its_start_up_objects_out_of_the_collectors_reach():
    """A full collection of an agent's start-up objects cost it 30-40 ms of CPU at the same tick in every agent of a
    swarm; once frozen, a collection looks only at what came after them. Run in a fresh interpreter, as an agent
    is (the test process's own objects would count otherwise)."""
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, check=True).stdout
    tracked, frozen, left = map(int, out.split())
    assert tracked > 10_000, tracked  # the agent's modules alone
    assert frozen >= 0.9 * tracked and left < 0.01 * tracked, (tracked, frozen, left)
