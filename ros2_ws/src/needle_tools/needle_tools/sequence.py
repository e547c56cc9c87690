"""
Messages a subscriber could not have seen, counted from publication sequence numbers (ROS-free).

A DDS writer numbers the messages it publishes 1, 2, 3, ...; rclpy hands the number to a
two-argument subscription callback as ``MessageInfo['publication_sequence_number']`` (rclpy 7.1
gives no publisher GID with it).  With one publisher matched, the messages before the first one
received (its number - 1) and every gap in the numbers were published but never received:
published before the subscription had matched the publisher, lost in transport, or overwritten
in the subscription's queue.  :class:`SequenceTracker` counts them per topic as ``unseen``.

What it cannot count is said, never guessed:

- while several publishers are matched their numbers interleave and no message says whose it
  is, so counting stops (``exact`` false: ``unseen`` is a lower bound) and starts again from the
  next message once one publisher is left, without counting what came before that message;
- a gap right after another publisher appeared may be a gap or the first message of a publisher
  that replaced the old one (whose earlier messages were all unseen): it counts as the gap, the
  smaller of the two, and ``exact`` turns false;
- the messages a publisher sent after the last one received (a lost tail) leave no number.
"""

from __future__ import annotations

from typing import Callable, Optional


class SequenceTracker:
    """
    Count the unseen messages of one topic from the sequence numbers of those received.

    The caller's fast path is ``if seq == tracker.expected: tracker.expected = seq + 1``, and
    :meth:`on_message` otherwise: consecutive messages cost one comparison; ``matched`` (the
    subscription's matched-publisher count, no graph query) and ``gids`` (a graph query) are
    called only on the first message, a gap or a number that goes back, and ``matched`` on each
    message while several publishers are matched.

    Attributes
    ----------
    expected : int
        The number the current stream's next message should carry (-1: none).
    unseen : int
        Messages published but never received (a lower bound unless ``exact``).
    exact : bool
        False once ``unseen`` may be short of the truth; ``note`` says why.
    note : str
        Why the count is not exact ('' while it is).

    """

    def __init__(self) -> None:
        self.expected = -1
        self.unseen = 0
        self.exact = True
        self.note = ''
        self._count_first = True  # the next baseline counts its number - 1 (none seen before)
        self._several = False
        self._resume = 0  # after a resubscription: the number expected before it
        self._publishers: frozenset[bytes] = frozenset()

    @property
    def several(self) -> bool:
        """True while several publishers are matched (counting suspended)."""
        return self._several

    def _inexact(self, note: str) -> None:
        if self.exact:
            self.exact = False
            self.note = note

    def resubscribed(self) -> None:
        """
        Take a new subscription on the same topic (its publishers changed QoS).

        A transient-local publisher sends its last messages again to the new subscription:
        numbers below the one expected are replays, not a new publisher.
        """
        if self.expected > 0:
            self._resume = self.expected
            self.expected = -1

    def on_message(self, seq: Optional[int], matched: Callable[[], int],
                   gids: Callable[[], frozenset[bytes]]) -> None:
        """
        Account a received message numbered ``seq`` (None: the middleware gives no numbers).

        Parameters
        ----------
        seq : int or None
            ``MessageInfo['publication_sequence_number']``.
        matched : callable
            The number of publishers the subscription has matched now.
        gids : callable
            The GIDs of the topic's publishers in the graph now.

        """
        if seq is not None and seq == self.expected:
            self.expected = seq + 1
            return
        if self._several:
            if matched() > 1:
                return
            # one publisher left: this message is a new baseline; what came before it is not
            # counted (some of it may have been received)
            self._several = False
            self._count_first = False
            self.expected = -1
        if seq is None or seq < 1:
            self._inexact('no publication sequence numbers from the middleware')
            self.expected = -1
            return
        if self._resume:
            if seq < self._resume:
                return  # a replay of a message received before
            self.expected, self._resume = self._resume, 0
        if matched() > 1:
            if self.expected < 0 and self._count_first:
                self.unseen += seq - 1  # none of this topic seen yet: still a lower bound
            self._count_first = False
            self._several = True
            self._inexact('several publishers at once: their sequence numbers interleave')
            self.expected = -1
            return
        publishers = gids()
        appeared = publishers - self._publishers
        self._publishers = publishers
        if self.expected < 0:  # a baseline: the topic's first message, or the first after several
            if self._count_first:
                self.unseen += seq - 1
            self._count_first = False
        elif seq < self.expected:  # the number went back: another (a new) publisher's stream
            self.unseen += seq - 1
        elif seq > self.expected:  # a gap
            self.unseen += seq - self.expected
            if appeared:
                self._inexact('a gap after a publisher appeared: a gap or a new publisher, '
                              'counted as the gap')
        self.expected = seq + 1
