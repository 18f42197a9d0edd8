"""One topic's DDS publication sequence numbers, as the logger follows them to hold back what a
resent message must precede (cospa_ros.deployment_recorder, "Ordering"); imports no rclpy."""
from __future__ import annotations

import heapq


class SequenceGaps:
    """One topic's publication sequence numbers: where the stream has a hole, and since when."""

    def __init__(self) -> None:
        self.next: int | None = None    # the next number in order
        self.last_source_ns = 0         # source time of number next - 1
        self.ahead: list[tuple[int, int]] = []  # (number, source time) received past a hole
        self.since_ns = 0               # arrival of the first message past the current hole

    def add(self, sequence: int, source_ns: int, arrival_ns: int) -> None:
        if self.next is None or sequence < self.next:  # first message, or a new publisher
            self.next, self.last_source_ns, self.ahead = sequence + 1, source_ns, []
        elif sequence == self.next:
            self.next, self.last_source_ns = sequence + 1, source_ns
            self._advance()
        else:
            if not self.ahead:
                self.since_ns = arrival_ns
            heapq.heappush(self.ahead, (sequence, source_ns))

    @property
    def bound_ns(self) -> int | None:
        """Messages published after this may be overtaken by the missing one; None: no hole."""
        return self.last_source_ns if self.ahead else None

    def give_up(self, now_ns: int) -> int:
        """Skip the current hole; returns how many numbers were in it."""
        lost = self.ahead[0][0] - self.next
        self.next = self.ahead[0][0]
        self._advance()
        self.since_ns = now_ns
        return lost

    def _advance(self) -> None:
        while self.ahead and self.ahead[0][0] <= self.next:
            sequence, source_ns = heapq.heappop(self.ahead)
            if sequence == self.next:
                self.next, self.last_source_ns = sequence + 1, source_ns
