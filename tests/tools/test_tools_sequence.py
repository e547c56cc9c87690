"""
SequenceTracker: the recorder's count of messages it could not have seen (pure, no ROS).

The recorder's per-message fast path is ``seq == tracker.expected``; ``feed`` below does the same,
so the probe counts here are the graph queries the recorder would make.
"""

import pytest

from needle_tools.sequence import SequenceTracker

pytestmark = pytest.mark.core

A = frozenset({b'A'})
B = frozenset({b'B'})


class Probe:
    """Stands in for the subscription and the graph; counts the graph queries."""

    def __init__(self, matched: int = 1, gids: frozenset = A) -> None:
        self.matched, self.gids, self.graph_queries = matched, gids, 0

    def count(self) -> int:
        return self.matched

    def query(self) -> frozenset:
        self.graph_queries += 1
        return self.gids


def feed(tracker: SequenceTracker, seqs, probe: Probe) -> None:
    for seq in seqs:
        if seq == tracker.expected:  # the recorder's inline fast path
            tracker.expected = seq + 1
        else:
            tracker.on_message(seq, probe.count, probe.query)


def test_consecutive_numbers_from_one_nothing_unseen_one_probe():
    t, probe = SequenceTracker(), Probe()
    feed(t, range(1, 1001), probe)
    assert (t.unseen, t.exact, t.note) == (0, True, '')
    assert probe.graph_queries == 1  # the first message only: none per message


def test_the_issue_case_first_number_191_of_204():
    """A publisher that published 190 before the recorder matched it, then 14 more."""
    t, probe = SequenceTracker(), Probe()
    feed(t, range(191, 205), probe)
    assert (t.unseen, t.exact) == (190, True)
    assert 14 + t.unseen == 204


@pytest.mark.parametrize('seqs, unseen', [
    ([1, 2, 5, 6, 10], 2 + 3),
    ([3, 4, 8], 2 + 3),
    ([1, 3, 5, 7], 3),
])
def test_gaps_are_counted(seqs, unseen):
    t, probe = SequenceTracker(), Probe()
    feed(t, seqs, probe)
    assert (t.unseen, t.exact) == (unseen, True)


def test_a_number_that_goes_back_starts_a_new_publisher():
    """A restarted publisher (one at a time): its messages before the first received count."""
    t, probe = SequenceTracker(), Probe()
    feed(t, range(1, 11), probe)
    probe.gids = B
    feed(t, range(4, 9), probe)  # the new one: 1..3 unseen
    assert (t.unseen, t.exact) == (3, True)
    feed(t, [10], probe)  # and a gap in its stream
    assert (t.unseen, t.exact) == (4, True)


def test_several_publishers_suspend_counting_and_say_lower_bound():
    t, probe = SequenceTracker(), Probe()
    feed(t, range(5, 11), probe)  # 4 unseen before the first
    probe.matched, probe.gids = 2, A | B  # a second publisher: the numbers interleave
    queries = probe.graph_queries
    feed(t, [11, 1, 12, 2, 13, 3, 20, 7], probe)
    assert t.several and not t.exact
    assert t.unseen == 4  # nothing guessed from interleaved numbers
    assert probe.graph_queries == queries  # and no graph query while suspended
    probe.matched, probe.gids = 1, B  # one left: the next message is a new baseline, not counted
    feed(t, [30, 31, 33], probe)
    assert not t.several
    assert t.unseen == 4 + 1
    assert not t.exact and t.note.startswith('several publishers')


def test_first_message_while_several_are_matched_counts_a_lower_bound():
    t, probe = SequenceTracker(), Probe(matched=2, gids=A | B)
    feed(t, [7, 3, 8], probe)
    assert (t.unseen, t.exact, t.several) == (6, False, True)


def test_a_gap_after_a_publisher_appeared_is_a_lower_bound():
    """A replaced publisher whose first number continues past the last: gap or new stream."""
    t, probe = SequenceTracker(), Probe()
    feed(t, range(1, 11), probe)
    probe.gids = B  # A left, B appeared (one matched at a time)
    feed(t, [15, 16], probe)
    assert t.unseen == 4  # the smaller reading (B's first 14 would be the other)
    assert not t.exact and t.note.startswith('a gap after a publisher appeared')


def test_no_sequence_numbers_is_unknown():
    t, probe = SequenceTracker(), Probe()
    feed(t, [None, None], probe)
    assert (t.unseen, t.exact) == (0, False)
    assert t.note == 'no publication sequence numbers from the middleware'


def test_replays_after_a_resubscription_are_not_a_new_publisher():
    """A transient-local publisher sends its last messages again to the new subscription."""
    t, probe = SequenceTracker(), Probe()
    feed(t, range(1, 21), probe)
    t.resubscribed()
    feed(t, [18, 19, 20], probe)  # replays
    feed(t, [23, 24], probe)  # 21, 22 published while it resubscribed
    assert (t.unseen, t.exact) == (2, True)
