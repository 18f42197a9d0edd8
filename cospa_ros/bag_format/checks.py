"""What can be wrong with a deployment bag, and the checks on its decoded contents.

The reader (`bag_format.read_archive`) and the validator (`bag_format.validate_archive`) call
the same checks, so a bag that validates is a bag that reads. Each problem names the bag, the
topic and the time, and says how to fix it.

One way to report a problem: every check of the package adds it to the `Problems` of its bag
(or archive) and goes on; a check after which the bag holds nothing more to read returns None
in place of what it reads, and its caller stops there. No check raises and none returns a list
of problems. `strict` is the one place where problems become a BagError, called only where the
caller asks for a readable archive (`read_archive` without `skip_bad`, and `find_bags` and
`read_storage` called without a `Problems` to report into).
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cospa_ros.contract import (
    COMMANDS_TOPIC,
    DEPLOYMENT_END,
    EPISODE_END,
    EPISODE_START,
    EPISODE_TOPIC,
    STAMP_RULE,
    STATE_TOPICS,
    STEP_TOPICS,
    EpisodeEvent,
)

BOUNDARY_HINT = ('publish episode_start before s_0 and episode_end after r_{H-1} on '
                 f'{EPISODE_TOPIC}; see docs/bag-format.md')
SALVAGE_HINT = 'run with --salvage (salvage=True) to keep the complete episodes before the cut'


def format_time(time_ns: int) -> str:
    return f'{time_ns / 1e9:.6f} s'


@dataclass(frozen=True)
class BagProblem:
    """One thing wrong with one bag: where it is, what it is and how to fix it."""

    bag: Path
    topic: str | None
    time_ns: int | None
    message: str
    hint: str = ''

    def __str__(self) -> str:
        where = str(self.bag)
        if self.topic:
            where += f' [{self.topic}]'
        if self.time_ns is not None:
            where += f' at t={format_time(self.time_ns)}'
        return f'{where}: {self.message}' + (f'\n    fix: {self.hint}' if self.hint else '')

    def to_dict(self) -> dict:
        return {'bag': str(self.bag), 'topic': self.topic, 'time_ns': self.time_ns,
                'message': self.message, 'hint': self.hint}

    @staticmethod
    def from_dict(body: Mapping) -> BagProblem:
        return BagProblem(Path(body['bag']), body['topic'], body['time_ns'], body['message'],
                          body['hint'])


class BagError(Exception):
    """An archive that cannot be read as it is; `problems` says what and where."""

    def __init__(self, problems: Sequence[BagProblem]) -> None:
        self.problems = list(problems)
        bags = {p.bag for p in self.problems}
        head = (f'{len(self.problems)} problem(s) in {len(bags)} bag(s):'
                if len(self.problems) > 1 else 'bag problem:')
        super().__init__('\n'.join([head, *(f'  {p}' for p in self.problems)]))


class Problems:
    """What the checks found wrong with one bag (or archive), in the order they found it."""

    def __init__(self, bag: Path) -> None:
        self.bag = Path(bag)
        self.found: list[BagProblem] = []

    def add(self, topic: str | None, time_ns: int | None, message: str, hint: str = '') -> None:
        """Report one problem of this bag: on `topic` (or the bag) at receive time `time_ns`.

        It returns None, so that a check after which there is nothing more to read can
        `return problems.add(...)`."""
        self.found.append(BagProblem(self.bag, topic, time_ns, message, hint))

    def __bool__(self) -> bool:
        return bool(self.found)

    def __len__(self) -> int:
        return len(self.found)

    def __iter__(self) -> Iterator[BagProblem]:
        return iter(self.found)


def strict(problems: Iterable[BagProblem]) -> None:
    """The one boundary between reporting and refusing: a BagError naming every problem, if any."""
    found = list(problems)
    if found:
        raise BagError(found)


@dataclass(frozen=True)
class Window:
    """The events of one complete episode: [start_ns, end_ns], inclusive, in bag time."""

    index: int
    start_ns: int
    end_ns: int
    steps: int | None            # what episode_end says; None when it says nothing
    hidden: float                # NaN when not recorded


@dataclass(frozen=True)
class Episode:
    """One complete episode of a bag: its window and the messages of its transitions."""

    window: Window
    steps: int
    messages: dict[str, slice | np.ndarray]  # each step topic -> its messages, in step order


def check_finite(problems: Problems, topic: str, times: np.ndarray, values: np.ndarray,
                 what: str, recorded: np.ndarray | None = None) -> None:
    """NaN or infinite `values` [n, ...] (message i was received at times[i]).

    `values` are what training gets (float32); `recorded` [n, ...] are the values as the bag
    holds them (float64), so that a finite value beyond float32's range is named as recorded.
    """
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    if not bad.any():
        return
    recorded = values if recorded is None else recorded
    first = int(np.argmax(bad))
    problems.add(topic, int(times[first]),
                 f'{int(bad.sum())} message(s) with NaN, infinite or beyond-float32 '
                 f'(|x| > {np.finfo(np.float32).max:.4g}) {what}, the first '
                 f'{recorded[first].tolist()}',
                 'fix the source of the values (a sensor fault or a diverged simulator), '
                 'or leave the deployment out with `cospa train --skip-bad`')


def check_increasing(problems: Problems, topic: str, times: np.ndarray,
                     stamps: np.ndarray) -> None:
    """header.stamp must increase from one message to the next."""
    back = np.flatnonzero(np.diff(stamps) <= 0)
    if not len(back):
        return
    i = int(back[0]) + 1
    unstamped = np.flatnonzero(stamps == 0)
    what = (f'header.stamp is zero in {len(unstamped)} of {len(stamps)} messages (unstamped), '
            f'the first at message {int(unstamped[0])}' if len(unstamped) else
            f'header.stamp does not increase: {format_time(int(stamps[i]))} after '
            f'{format_time(int(stamps[i - 1]))} ({len(back)} time(s))')
    problems.add(topic, int(times[int(unstamped[0]) if len(unstamped) else i]), what,
                 STAMP_RULE)


def episode_windows(problems: Problems, events: Sequence[tuple[int, EpisodeEvent]],
                    salvage: bool) -> tuple[list[Window], int | None]:
    """The complete episodes' windows by the episode events, checking every boundary; and the
    time of the cut (the start of an episode left open at the end of the bag, which `salvage`
    drops with its messages instead of reporting it), or None."""
    windows: list[Window] = []
    open_event: tuple[int, EpisodeEvent] | None = None
    complete, last_index = 0, -1   # complete episodes, malformed ones included
    for t, event in events:
        if event.event == EPISODE_START:
            if open_event is not None:
                problems.add(
                    EPISODE_TOPIC, open_event[0],
                    f'episode {open_event[1].episode} has no episode_end before the '
                    f'episode_start of episode {event.episode} at {format_time(t)}',
                    BOUNDARY_HINT)
            expected = last_index + 1
            if event.episode != expected:
                problems.add(EPISODE_TOPIC, t,
                             f'episode_start of episode {event.episode}; '
                             f'expected episode {expected}',
                             'number the episodes 0, 1, 2, ... in order')
            open_event = (t, event)
        elif event.event == EPISODE_END:
            if open_event is None or open_event[1].episode != event.episode:
                problems.add(EPISODE_TOPIC, t,
                             f'episode_end of episode {event.episode} without '
                             'its episode_start', BOUNDARY_HINT)
            else:
                complete, last_index = complete + 1, event.episode
                steps, hidden = event.get('steps'), open_event[1].get('hidden')
                if (steps is not None and not isinstance(steps, int)) or not isinstance(
                        hidden, int | float | None):
                    problems.add(EPISODE_TOPIC, open_event[0],
                                 f'episode {open_event[1].episode}: malformed steps {steps!r} '
                                 f'or hidden {hidden!r}', 'steps is an int, hidden a number')
                else:
                    windows.append(Window(open_event[1].episode, open_event[0], t, steps,
                                          float('nan') if hidden is None else float(hidden)))
            open_event = None
        elif event.event == DEPLOYMENT_END and event.get('episodes') not in (None, complete):
            problems.add(EPISODE_TOPIC, t,
                         f'deployment_end says {event.get("episodes")} episodes; '
                         f'the bag holds {complete}', BOUNDARY_HINT)
    if open_event is None:
        return windows, None
    if not salvage:
        problems.add(EPISODE_TOPIC, open_event[0],
                     f'episode {open_event[1].episode} starts but has no '
                     'episode_end: the recording stopped mid-episode',
                     SALVAGE_HINT)
    return windows, open_event[0]


def segment_episodes(problems: Problems, windows: Sequence[Window], cut_ns: int | None,
                     times: Mapping[str, np.ndarray]) -> list[Episode]:
    """A lockstep deployment's episodes: its step topics split at the episode windows.

    `times` holds the sorted receive times of each step topic the bag records (STEP_TOPICS: the
    states, the commands and, where recorded, the rewards and the odometry). Every message lies
    in a window (up to the cut), and an episode of `steps` steps holds steps+1 messages of each
    state topic (STATE_TOPICS) and steps of the others, the k-th of each topic its step k.
    """
    starts = np.array([w.start_ns for w in windows], np.int64)
    ends = np.array([w.end_ns for w in windows], np.int64)
    topics = [t for t in STEP_TOPICS if t in times]
    bounds = {}
    for topic in topics:
        t = times[topic]
        first, last = np.searchsorted(t, starts, 'left'), np.searchsorted(t, ends, 'right')
        bounds[topic] = first, last
        n_in = int((last - first).sum())
        n_considered = len(t) if cut_ns is None else int(np.searchsorted(t, cut_ns, 'left'))
        if n_in < n_considered:
            inside = np.zeros(len(t), bool)
            for a, b in zip(first, last, strict=True):
                inside[a:b] = True
            outside = np.flatnonzero(~inside[:n_considered])
            problems.add(topic, int(t[outside[0]]),
                         f'{len(outside)} message(s) lie outside any episode',
                         BOUNDARY_HINT)

    episodes = []
    for k, window in enumerate(windows):
        counts = {topic: int(bounds[topic][1][k] - bounds[topic][0][k]) for topic in topics}
        steps = counts[COMMANDS_TOPIC] if window.steps is None else window.steps
        expected = {t: steps + (t in STATE_TOPICS) for t in topics}
        if counts != expected:
            got = ', '.join(f'{counts[x]} on {x}' for x in topics)
            want = ', '.join(f'{expected[x]} on {x}' for x in topics)
            problems.add(EPISODE_TOPIC, window.start_ns,
                         f'episode {window.index} of {steps} steps has {got}; '
                         f'expected {steps + 1} states and {steps} commands '
                         f'({want})', 'publish H+1 messages of each state topic '
                         '(s_0..s_H), and H commands (and rewards) between the '
                         'episode events, or record the deployment as realtime '
                         '(docs/bag-format.md)')
            continue
        episodes.append(Episode(window, steps, {
            topic: slice(int(bounds[topic][0][k]), int(bounds[topic][1][k])) for topic in topics}))
    return episodes
