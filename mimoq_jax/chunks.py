"""Training in chunks whose length is chosen by time, with few compilations.

A chunk is one jitted call of ``max_steps`` scan iterations of which the first
``n_active`` (a traced scalar, ``<= max_steps``) run ``agent.update_n(state, data, 1)``
and the rest skip. So one executable serves every chunk length up to its size -- the
loop can cut a chunk at any evaluation or checkpoint step without compiling a new size
-- and a size is picked by measured time from a few powers of two.

The skip is a ``lax.cond`` on an unbatched predicate, so it stays a real branch under
``vmap`` too, and the per-step numbers do not depend on how steps are cut into chunks
(a resumed run equals an uninterrupted one). A chunk hands back every step's metrics,
not their mean: ``mimoq_jax.windows`` adds them up over fixed step windows, so the
records do not depend on the cut either.
"""

from __future__ import annotations

import atexit
import threading
from typing import Any, Callable

import jax
import jax.numpy as jnp

# Chunk sizes the loop may compile: powers of two. The first is the probe.
PROBE_STEPS = 256
CHUNK_SIZES = tuple(2 ** k for k in range(4, 17))


class MaskedChunks:
    """Stands in for an agent where ``seeds.SeedRunner`` expects one: its ``update_n``
    takes ``(data, n_active)`` as the data, runs ``n_active <= num_steps`` updates and
    returns every step's metrics ``(num_steps, ...)`` (zeros past ``n_active``).
    Everything else is the wrapped agent's."""

    def __init__(self, agent: Any):
        self.agent = agent

    def __getattr__(self, name: str) -> Any:
        return getattr(self.agent, name)

    def update_n(self, state, data_and_count, num_steps: int):
        data, n_active = data_and_count
        one = lambda s: self.agent.update_n(s, data, 1)
        shapes = jax.eval_shape(one, state)[1]
        skip = lambda s: (s, jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes))

        def body(s, i):
            return jax.lax.cond(i < n_active, one, skip, s)

        return jax.lax.scan(body, state, jnp.arange(num_steps))


def choose_chunk_size(seconds_per_step: float, target_seconds: float,
                      sizes: tuple[int, ...] = CHUNK_SIZES) -> int:
    """The largest of ``sizes`` whose chunk takes at most ``target_seconds`` (the smallest
    when even that takes longer)."""
    fitting = [s for s in sizes if s * seconds_per_step <= target_seconds]
    return max(fitting) if fitting else min(sizes)


def size_cap(intervals: tuple[int, ...], sizes: tuple[int, ...] = CHUNK_SIZES) -> int:
    """The smallest of ``sizes`` that holds the shortest interval in ``intervals`` (0 =
    never): chunks are cut at every multiple, so a larger executable would only run
    skipped steps. The largest size when there is no interval."""
    shortest = min((i for i in intervals if i > 0), default=None)
    if shortest is None:
        return max(sizes)
    return next((s for s in sorted(sizes) if s >= shortest), max(sizes))


def next_chunk_length(step: int, total: int, size: int, every: tuple[int, ...]) -> int:
    """Steps in the next chunk: at most ``size``, ending no later than the next multiple
    of each interval in ``every`` (0 = never) and than ``total``."""
    end = min(total, step + size)
    for interval in every:
        if interval > 0:
            end = min(end, (step // interval + 1) * interval)
    return end - step


class StopRequest:
    """Set by a signal handler (plain attributes: no lock a handler could deadlock on);
    the loop checks it while it waits for a chunk. ``armed`` while a loop runs."""

    def __init__(self) -> None:
        self.reason: str | None = None
        self.armed = False

    def set(self, reason: str = "stop requested") -> None:
        self.reason = self.reason or reason

    def request(self, reason: str) -> None:
        """For a signal handler. While a loop runs, ask it to checkpoint and stop. Before
        (start-up: nothing to checkpoint yet) or after it, stop at once: raise
        ``KeyboardInterrupt``, so a long start-up does not hold the program. A request
        after the first only repeats it, so it cannot cut the answer short."""
        first = self.reason is None
        self.set(reason)
        if first and not self.armed:
            raise KeyboardInterrupt(reason)

    def __bool__(self) -> bool:
        return self.reason is not None


class StopRequested(Exception):
    """Raised where the loop notices a stop request (caught by the loop itself)."""


class Interrupted(KeyboardInterrupt):
    """A stop request answered at ``step``. ``checkpoint_step``: the run's newest
    checkpoint (``step`` itself, once any step ran or was resumed), None when there is
    none yet (stopped while the first chunk compiled)."""

    def __init__(self, step: int, reason: str, checkpoint_step: int | None = None):
        super().__init__(f"{reason}: stopped at step {step}")
        self.step, self.checkpoint_step = step, checkpoint_step


_IN_FLIGHT: set[threading.Thread] = set()


def wait_for_background() -> None:
    """Wait for chunks left running by a stop (registered at exit, so a process that
    exits normally does not tear the runtime down under a running computation)."""
    for thread in list(_IN_FLIGHT):
        thread.join()


atexit.register(wait_for_background)


def run_in_background(fn: Callable[[], Any], stop: StopRequest | None,
                      poll_seconds: float = 0.05) -> Any:
    """``fn()`` in a daemon thread, the caller polling ``stop`` meanwhile; returns its
    result, or raises ``StopRequested`` when a stop is requested first (the thread is
    left to finish on its own: what it computes is dropped; ``wait_for_background``
    joins it). A compilation or a long chunk thus never delays the answer to a signal."""
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["out"] = fn()
        except BaseException as e:  # handed to the caller's thread
            box["err"] = e
        finally:
            _IN_FLIGHT.discard(threading.current_thread())

    thread = threading.Thread(target=target, daemon=True, name="train-chunk")
    _IN_FLIGHT.add(thread)
    thread.start()
    while thread.is_alive():
        thread.join(poll_seconds)
        if stop:
            raise StopRequested
    if "err" in box:
        raise box["err"]
    return box["out"]
