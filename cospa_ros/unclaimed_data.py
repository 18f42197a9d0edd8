"""What the logger released outside any deployment, kept for a deployment_start that comes late.

The logger may match the robot's episode writer after its data writers (DDS discovery is not
symmetric), so the first data of a deployment can be released before the deployment_start it
follows. Each such message stays at hand for `keep_ns` of publication time, and a late start
takes back what was published after it. A start later than that learns which of its data was
let go, so that the logger can say what its bag lacks. Imports no rclpy.
"""
from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field


@dataclass
class Reclaimed:
    """What a deployment_start published at `start_ns` takes back, and what it came too late
    for: the per-topic counts of its messages let go, published from `start_ns` to
    `lost_until_ns` (at least these counts where `lost_exact` is False)."""

    messages: list[tuple[int, str, int, bytes]] = field(default_factory=list)
    lost: Counter[str] = field(default_factory=Counter)
    lost_until_ns: int | None = None
    lost_exact: bool = True

    def describe_lost(self, start_ns: int) -> str:
        """What was lost, e.g. '0.412 s of data (/joint_states: 40, /cospa/command: 40)'."""
        counts = ', '.join(f'{topic}: {n}' for topic, n in sorted(self.lost.items()))
        return (f'{(self.lost_until_ns - start_ns) * 1e-9:.3f} s of data ('
                f'{"" if self.lost_exact else "at least "}{counts})')


class UnclaimedData:
    """The messages released outside a deployment over the last `keep_ns` of publication time
    (source time, topic, bag time, bytes), in release order; of those let go, the source time
    and topic of the last `keep_ns` more, so that a start up to twice as late is told exactly
    what it lost."""

    def __init__(self, keep_ns: int) -> None:
        self.keep_ns = keep_ns
        self._held: deque[tuple[int, str, int, bytes]] = deque()
        self._let_go: deque[tuple[int, str]] = deque()
        self._forgotten_until_ns: int | None = None  # the last let go whose topic is forgotten

    def keep(self, source_ns: int, topic: str, time_ns: int, data: bytes) -> None:
        """Hold a message released outside a deployment; let go what has been held too long."""
        self._held.append((source_ns, topic, time_ns, data))
        while source_ns - self._held[0][0] > self.keep_ns:
            old_source_ns, old_topic, _, _ = self._held.popleft()
            self._let_go.append((old_source_ns, old_topic))
        while self._let_go and source_ns - self._let_go[0][0] > 2 * self.keep_ns:
            self._forgotten_until_ns = self._let_go.popleft()[0]

    def reclaim(self, start_ns: int) -> Reclaimed:
        """Take back what was published after a deployment_start published at `start_ns`."""
        reclaimed, held = Reclaimed(), self._held
        self._held = deque()
        for message in held:
            (reclaimed.messages if message[0] > start_ns else self._held).append(message)
        if self._forgotten_until_ns is not None and self._forgotten_until_ns > start_ns:
            reclaimed.lost_exact, reclaimed.lost_until_ns = False, self._forgotten_until_ns
        for source_ns, topic in self._let_go:
            if source_ns > start_ns:
                reclaimed.lost[topic] += 1
                reclaimed.lost_until_ns = source_ns
        self._let_go.clear()  # told once
        self._forgotten_until_ns = None
        return reclaimed
