//! Sequence-number accounting: every flotilla publisher numbers its messages 0, 1, 2, … on
//! its key, so a number skipped on a channel is a message lost before it reached us.

/// Tracks one channel's sequence numbers: the one policy for the recorder's gap counts
/// and the live analysis's.
#[derive(Debug, Clone, Default)]
pub struct SequenceTracker {
    last: Option<u64>,
    /// Sequence numbers missing so far.
    pub(crate) gaps: u64,
    /// Times the publisher started again from 0 (a restarted process).
    pub(crate) restarts: u64,
}

impl SequenceTracker {
    /// Accounts for `sequence` and returns how many numbers it shows to be missing.
    ///
    /// A number above the next expected one counts the numbers skipped. A number at or below
    /// the last one is not a loss: 0 means the publisher restarted (counting resumes from
    /// it); anything else is a duplicate or late arrival and is ignored, so a gap already
    /// counted is not counted twice.
    ///
    /// Any `u64` is accepted: the counts saturate at `u64::MAX` rather than overflow.
    pub fn observe(&mut self, sequence: u64) -> u64 {
        let Some(last) = self.last else {
            // The first message seen: whatever came before it was before the recording.
            self.last = Some(sequence);
            return 0;
        };
        if sequence > last {
            // `sequence > last`, so this cannot underflow.
            let missing = sequence - last - 1;
            self.gaps = self.gaps.saturating_add(missing);
            self.last = Some(sequence);
            missing
        } else {
            if sequence == 0 && last > 0 {
                self.restarts = self.restarts.saturating_add(1);
                self.last = Some(0);
            }
            0
        }
    }
}

impl SequenceTracker {
    /// Sequence numbers missing so far.
    #[must_use]
    pub fn gaps(&self) -> u64 {
        self.gaps
    }

    /// Times the publisher started again from 0.
    #[must_use]
    pub fn restarts(&self) -> u64 {
        self.restarts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn consecutive_numbers_have_no_gaps() {
        let mut t = SequenceTracker::default();
        for s in 5..100 {
            assert_eq!(t.observe(s), 0);
        }
        assert_eq!(t.gaps, 0);
    }

    #[test]
    fn skipped_numbers_are_counted() {
        let mut t = SequenceTracker::default();
        t.observe(0);
        t.observe(1);
        assert_eq!(t.observe(3), 1);
        assert_eq!(t.observe(10), 6);
        assert_eq!(t.gaps, 7);
    }

    #[test]
    fn duplicates_late_arrivals_and_restarts_are_not_losses() {
        let mut t = SequenceTracker::default();
        t.observe(0);
        t.observe(2); // 1 lost
        assert_eq!(t.observe(1), 0); // late: not counted again
        assert_eq!(t.observe(2), 0); // duplicate
        assert_eq!(t.observe(3), 0);
        assert_eq!(t.observe(0), 0); // restarted publisher
        assert_eq!(t.observe(1), 0);
        assert_eq!((t.gaps, t.restarts), (1, 1));
    }

    #[test]
    fn extreme_numbers_saturate_instead_of_overflowing() {
        let mut t = SequenceTracker::default();
        assert_eq!(t.observe(u64::MAX), 0); // first seen: nothing before it counts
        assert_eq!(t.observe(u64::MAX), 0); // duplicate of the largest number
        assert_eq!(t.observe(0), 0); // restart
        assert_eq!(t.observe(u64::MAX), u64::MAX - 1);
        assert_eq!(t.observe(0), 0);
        assert_eq!(t.observe(u64::MAX), u64::MAX - 1);
        assert_eq!((t.gaps, t.restarts), (u64::MAX, 2));
    }
}
