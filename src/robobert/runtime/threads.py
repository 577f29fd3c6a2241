"""CPU thread counts that stay fast when other processes share the cores.

torch's CPU kernels run on OpenMP (GNU libgomp in the CPU wheels), and torch starts as many threads as
there are cores, whether or not they are free. With more threads than free cores a step collapses: a
barrier waits for a thread the kernel has descheduled while its partners spin (libgomp spins about
300,000 times before it sleeps), and a `tiny` step has thousands of parallel regions.

:func:`choose_threads` counts the cores this process may use (affinity and cgroup quota) and how busy
the others keep them (sampled from ``/proc/stat`` minus this process's own time; niced background work
that yields to this process is not counted), and picks one thread per free core; :func:`apply` sets it
and :meth:`ThreadChoice.describe` says what was chosen and why. :class:`ThreadGovernor` re-checks during
a long run, so a job that started on an idle machine drops to fewer threads when others start, and goes
back up when they stop. OpenMP's wait policy is left at its default (spinning) unless the user exported
``OMP_WAIT_POLICY``: with threads matched to free cores the spinning costs nothing, and sleeping at every
barrier (``OMP_WAIT_POLICY=PASSIVE``) made a 2-thread `tiny` step on an idle 2-core machine 1.85 times
slower (1472 against 795 ms), slower than one thread; on a busy machine the choice is one thread, for
which the policy does not matter (docs/train.md, "CPU threads on shared machines").

Worker processes that run side by side (collection, evaluation) each get ``free // workers``
threads (at least one): ``choose_threads(workers=n)``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from pathlib import Path

def wait_policy() -> str:
    """The OpenMP wait policy in effect, as :meth:`ThreadChoice.describe` prints it."""
    value = os.environ.get("OMP_WAIT_POLICY")
    if value is None:
        return "OpenMP default (spinning)"
    return f"OMP_WAIT_POLICY={value}"


def usable_cores() -> int:
    """Cores this process may run on: its CPU affinity, capped by a cgroup v2 CPU quota if one is set."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    try:
        quota, period = Path("/sys/fs/cgroup/cpu.max").read_text().split()[:2]
        if quota != "max":
            cores = min(cores, max(1, math.ceil(int(quota) / int(period))))
    except (OSError, ValueError):
        pass
    return max(1, cores)


def niced_work_yields() -> bool:
    """Whether other processes' *niced* CPU time (``nice`` > 0) leaves the cores to this process: true
    when this process runs at niceness 0 or less and the kernel honours niceness across sessions (no
    autogroup scheduling, ``/proc/sys/kernel/sched_autogroup_enabled`` 0 or absent). With autogroup on
    (the default of many desktop kernels) a niced job in another terminal gets an equal share anyway."""
    try:
        if os.getpriority(os.PRIO_PROCESS, 0) > 0:
            return False
    except (AttributeError, OSError):
        return False
    try:
        return Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "0"
    except OSError:
        return True


def _cpu_jiffies(niced_yields: bool | None = None) -> tuple[int, int] | None:
    """(busy, total) jiffies of all CPUs since boot, from ``/proc/stat``; None where it is absent.

    Niced time (the second column) counts as idle when it yields to this process
    (:func:`niced_work_yields`): background jobs started with ``nice`` do not take cores from it."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
    except OSError:
        return None
    values = [int(v) for v in fields[:8]]
    idle = values[3] + values[4]  # idle + iowait
    if niced_work_yields() if niced_yields is None else niced_yields:
        idle += values[1]
    return sum(values) - idle, sum(values)


def _own_jiffies() -> int:
    """CPU time this process (all its threads) has used, in jiffies."""
    t = os.times()
    return round((t.user + t.system) * os.sysconf("SC_CLK_TCK"))


class LoadSampler:
    """Cores kept busy by *other* processes between two calls of :meth:`sample` (niced work that yields
    to this process left out, :func:`niced_work_yields`)."""

    def __init__(self) -> None:
        self._last = self._read()

    @staticmethod
    def _read() -> tuple[int, int, int] | None:
        cpu = _cpu_jiffies()
        return None if cpu is None else (cpu[0], cpu[1], _own_jiffies())

    def sample(self) -> float | None:
        """Busy cores outside this process since the previous call (None: no ``/proc/stat``, too short)."""
        now, last = self._read(), self._last
        if now is None or last is None or now[1] - last[1] <= 0:
            return None
        self._last = now
        n_cpu = os.cpu_count() or 1
        others = (now[0] - last[0]) - (now[2] - last[2])
        return max(0.0, n_cpu * others / (now[1] - last[1]))


def busy_elsewhere(interval: float = 0.3) -> float | None:
    """Cores other processes keep busy, measured over ``interval`` seconds (None where not measurable)."""
    sampler = LoadSampler()
    time.sleep(interval)
    return sampler.sample()


def free_cores(cores: int, busy: float | None) -> int:
    """Whole cores left for this process: ``cores - busy``, rounded, at least 1."""
    if busy is None:
        return cores
    return max(1, min(cores, math.floor(cores - busy + 0.5)))


@dataclasses.dataclass(frozen=True)
class ThreadChoice:
    """``threads`` intra-op threads for this process, and how they were chosen."""

    threads: int
    cores: int
    busy: float | None  # cores busy in other processes when chosen (None: given, or not measurable)
    requested: int | None  # --threads, when given
    workers: int = 1  # processes computing side by side, each with ``threads`` threads

    def describe(self) -> str:
        """One line: what was chosen, why, and how to change it."""
        if self.requested:
            why = "as asked with --threads"
        elif self.busy is None:
            why = "one per usable core (the load is not measurable here)"
        else:
            why = f"one per free core; {self.busy:.1f} busy in other processes"
        each = f" in each of {self.workers} worker processes" if self.workers > 1 else ""
        return (f"torch threads: {self.threads}{each}, {self.cores} usable core(s) ({why}; {wait_policy()}); "
                f"--threads N to override")


def choose_threads(requested: int | None = None, *, workers: int = 1, busy: float | None = None,
                   cores: int | None = None, interval: float = 0.3) -> ThreadChoice:
    """The thread count for each of ``workers`` processes that will compute side by side.

    ``requested`` (``--threads``) wins when given; otherwise ``free cores // workers`` (at least 1),
    with the other processes' load measured over ``interval`` s unless ``busy`` is given.
    """
    cores = usable_cores() if cores is None else cores
    if requested is not None:
        if requested < 1:
            raise ValueError(f"--threads must be >= 1, got {requested}")
        return ThreadChoice(requested, cores, None, requested, workers)
    if busy is None:
        busy = busy_elsewhere(interval)
    return ThreadChoice(max(1, free_cores(cores, busy) // max(1, workers)), cores, busy, None, workers)


def apply(choice: ThreadChoice) -> ThreadChoice:
    """Set torch's intra-op threads to ``choice.threads`` (and inter-op threads to 1 when still possible)."""
    import torch

    torch.set_num_threads(choice.threads)
    try:
        torch.set_num_interop_threads(1)  # allowed once, before any inter-op work; nothing here uses it
    except RuntimeError:
        pass
    return choice


def configure(requested: int | None = None, *, workers: int = 1, log=print) -> ThreadChoice:
    """:func:`choose_threads` + :func:`apply`, printing the choice (``log=None``: silent)."""
    choice = apply(choose_threads(requested, workers=workers))
    if log is not None:
        log(f"[robobert] {choice.describe()}")
    return choice


class ThreadGovernor:
    """Re-checks the free cores every ``every_s`` seconds of a long job and adjusts torch's threads.

    Call :meth:`tick` between steps; it returns the new :class:`ThreadChoice` when the count changed
    (the caller prints it), else None. A count given with ``--threads`` is never changed.
    """

    def __init__(self, choice: ThreadChoice, every_s: float = 10.0) -> None:
        self.choice = choice
        self.every_s = every_s
        self._sampler = LoadSampler()
        self._last = time.monotonic()

    def tick(self) -> ThreadChoice | None:
        if self.choice.requested is not None or time.monotonic() - self._last < self.every_s:
            return None
        self._last = time.monotonic()
        busy = self._sampler.sample()
        if busy is None:
            return None
        threads = free_cores(self.choice.cores, busy)
        if threads == self.choice.threads:
            return None
        self.choice = apply(dataclasses.replace(self.choice, threads=threads, busy=busy))
        return self.choice
