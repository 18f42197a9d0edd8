"""When a realtime simulator's ticks are due: the control steps on the wall clock, jittered.

ROS-free (no rclpy): sim_nodes.sim_node arms a one-shot timer for each deadline this returns,
and a plain unit test checks the deadlines themselves.
"""
from __future__ import annotations

import numpy as np


class StepPacer:
    """The deadlines, in nanoseconds of a steady clock, of the ticks of a realtime run.

    Each control step lasts `period_ns` * (1 + U(-jitter, jitter)) on the wall, drawn per step
    from a generator seeded by `seed`, so that a run repeats its delays; its `state_rate` ticks
    are evenly spaced over it, the last at its end (where the step's reward and last state go
    out). Sim time is not the pacer's business: a step is one control step of sim time however
    long it lasted on the wall. A tick served late (a busy machine) does not make the next ones
    burst to catch up: a deadline already past when it is asked for moves to the time asked
    at, and the step's remaining ticks keep their spacing from there.
    """

    def __init__(self, period_ns: int, state_rate: int = 1, jitter: float = 0.0,
                 seed: int = 0) -> None:
        if period_ns < 1 or state_rate < 1:
            raise ValueError(f'period_ns {period_ns} and state_rate {state_rate} must be >= 1')
        if not 0.0 <= jitter <= 1.0:
            raise ValueError(f'jitter {jitter}: a fraction of the period, in [0, 1]')
        self.period_ns, self.state_rate, self.jitter = period_ns, state_rate, jitter
        self._rng = np.random.default_rng(seed)
        self._start = self._length = self._part = 0

    @property
    def step_length_ns(self) -> int:
        """How long the running step lasts on the wall."""
        return self._length

    def start(self, now_ns: int) -> int:
        """The first tick's deadline, for a run whose first state went out at `now_ns`."""
        self._begin_step(now_ns)
        return self._deadline()

    def next(self, now_ns: int) -> int:
        """The deadline of the tick after the one served at `now_ns`."""
        self._part += 1
        if self._part == self.state_rate:
            self._begin_step(self._start + self._length)
        deadline = self._deadline()
        if deadline < now_ns:  # behind: shift the rest of the step, do not burst
            self._start += now_ns - deadline
            deadline = now_ns
        return deadline

    def _begin_step(self, start_ns: int) -> None:
        self._start, self._part = start_ns, 0
        self._length = round(self.period_ns * (1.0 + self._rng.uniform(-self.jitter,
                                                                         self.jitter)))

    def _deadline(self) -> int:
        return self._start + (self._part + 1) * self._length // self.state_rate
