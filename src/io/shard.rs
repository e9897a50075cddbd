//! Shards of a run (`--shard I/N`): episodes split by index into N contiguous ranges, shard I
//! (0-based) taking the I-th, so shards' outputs put one after another are the whole run's.

use crate::error::{Error, Result};
use std::ops::Range;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// The episodes of this shard among `n`: `[I n / N, (I + 1) n / N)` (sizes differ by at
    /// most one).
    pub fn range(&self, n: usize) -> Range<usize> {
        // In u128: I n overflows usize for shard counts near usize::MAX.
        let at = |i: usize| (i as u128 * n as u128 / self.count as u128) as usize;
        at(self.index)..at(self.index + 1)
    }
}

impl std::str::FromStr for Shard {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        let bad = || {
            Error::InvalidConfig(format!(
                "shard {s:?}: expected I/N with 0 <= I < N (e.g. 0/4 for the first of four)"
            ))
        };
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if index >= count {
            return Err(bad());
        }
        Ok(Self { index, count })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_cover_every_episode_once_in_order() {
        for n in [0, 1, 5, 7, 100] {
            for count in 1..=9 {
                let ranges: Vec<_> = (0..count)
                    .map(|index| Shard { index, count }.range(n))
                    .collect();
                assert_eq!(ranges[0].start, 0);
                assert_eq!(ranges[count - 1].end, n);
                for w in ranges.windows(2) {
                    assert_eq!(w[0].end, w[1].start);
                    assert!(w[0].len().abs_diff(w[1].len()) <= 1);
                }
            }
        }
        assert_eq!(
            "2/4".parse::<Shard>().unwrap(),
            Shard { index: 2, count: 4 }
        );
        let huge = Shard {
            index: usize::MAX - 1,
            count: usize::MAX,
        };
        assert_eq!(huge.range(2), 1..2);
        for bad in ["4/4", "1", "a/2", "1/0", "-1/3"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }
}
