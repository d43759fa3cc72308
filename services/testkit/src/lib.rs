//! Seeded, deterministic test inputs for the bounded fuzz runs of the test script.
//!
//! A dev-dependency only: the hostile-input and fuzz tests of the services draw their cases
//! from a [`FuzzRng`] with a fixed seed, so a run gives the same cases on every machine and
//! every time, and a failure found is a failure reproduced. No wall-clock or OS seeds: a
//! test that wants a different search takes another fixed seed (or one from its
//! environment) and says so.
//!
//! [`mutate`] gives the byte-level mutations those tests share: bit flips, truncations,
//! inserted junk, a little-endian "length" overwritten with a huge value, and a span
//! spliced in from elsewhere. Mutations only one format needs (protobuf varints, TOML
//! lines) stay in that format's test, which can mix them with [`mutate_once`].

/// SplitMix64 (Steele, Lea and Flood): small, fast, seeded, the same on every platform;
/// enough to pick test inputs, not for anything that needs real randomness.
#[derive(Debug, Clone)]
pub struct FuzzRng(u64);

impl FuzzRng {
    /// A generator whose stream is fixed by `seed`.
    pub fn new(seed: u64) -> Self {
        FuzzRng(seed)
    }

    /// The next number of the stream.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// A number in `0..n` (nearly uniform: the modulo bias is negligible for test sizes);
    /// `0` when `n` is `0`, so an index into an empty buffer need not be special-cased
    /// before the call.
    pub fn below(&mut self, n: usize) -> usize {
        // The remainder is below `n`, so it fits in a usize.
        (self.next_u64() % n.max(1) as u64) as usize
    }

    /// True once in `one_in` calls, on average (always for `one_in` of 0 or 1).
    pub fn chance(&mut self, one_in: usize) -> bool {
        self.below(one_in) == 0
    }

    /// One of `items`. Panics if `items` is empty.
    pub fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.below(items.len())]
    }

    /// Arbitrary bytes, `0..=max_len` of them.
    pub fn bytes(&mut self, max_len: usize) -> Vec<u8> {
        let n = self.below(max_len.saturating_add(1));
        (0..n).map(|_| self.next_u64() as u8).collect()
    }
}

/// `input` with one to four mutations of [`mutate_once`] applied.
pub fn mutate(rng: &mut FuzzRng, input: &[u8]) -> Vec<u8> {
    let mut out = input.to_vec();
    for _ in 0..=rng.below(4) {
        mutate_once(rng, &mut out);
    }
    out
}

/// One mutation of `bytes`, in place: up to eight bit flips, a cut, up to 16 junk bytes
/// inserted, a u64 or u32 "length" written anywhere (all-ones, 2⁴⁰, `u32::MAX`, or just
/// past the end), or a span of up to 512 bytes copied to elsewhere. Empty `bytes` get junk.
pub fn mutate_once(rng: &mut FuzzRng, bytes: &mut Vec<u8>) {
    if bytes.is_empty() {
        let junk = 1 + rng.below(16);
        bytes.extend((0..junk).map(|_| rng.next_u64() as u8));
        return;
    }
    match rng.below(6) {
        0 => {
            for _ in 0..=rng.below(8) {
                let at = rng.below(bytes.len());
                bytes[at] ^= 1 << rng.below(8);
            }
        }
        1 => bytes.truncate(rng.below(bytes.len())),
        2 => {
            let at = rng.below(bytes.len() + 1);
            let junk = rng.bytes(16);
            bytes.splice(at..at, junk);
        }
        3 | 4 => {
            let at = rng.below(bytes.len());
            let value: u64 = match rng.below(4) {
                0 => u64::MAX,
                1 => 1 << 40,
                2 => u64::from(u32::MAX),
                _ => bytes.len() as u64 + rng.below(64) as u64,
            };
            let width = if rng.chance(2) { 8 } else { 4 };
            for (slot, b) in bytes.iter_mut().skip(at).zip(value.to_le_bytes().iter().take(width)) {
                *slot = *b;
            }
        }
        _ => {
            let from = rng.below(bytes.len());
            let len = rng.below(512).min(bytes.len() - from);
            let span = bytes[from..from + len].to_vec();
            let to = rng.below(bytes.len() + 1);
            bytes.splice(to..to, span);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_seed_gives_the_same_stream() {
        let (mut a, mut b) = (FuzzRng::new(2010), FuzzRng::new(2010));
        let first: Vec<u64> = (0..100).map(|_| a.next_u64()).collect();
        assert!(first.iter().all(|&x| x == b.next_u64()));
        assert_ne!(first, (0..100).map(|_| FuzzRng::new(2011).next_u64()).collect::<Vec<_>>());
        // The reference values of SplitMix64 seeded with 0.
        let mut z = FuzzRng::new(0);
        assert_eq!(z.next_u64(), 0xE220_A839_7B1D_CDAF);
        assert_eq!(z.next_u64(), 0x6E78_9E6A_A1B9_65F4);
        let input: Vec<u8> = (0..=255).collect();
        let (mut a, mut b) = (FuzzRng::new(7), FuzzRng::new(7));
        for _ in 0..100 {
            assert_eq!(mutate(&mut a, &input), mutate(&mut b, &input));
            assert_eq!(a.bytes(40), b.bytes(40));
        }
    }

    #[test]
    fn below_stays_below() {
        let mut rng = FuzzRng::new(1);
        for n in [1, 2, 3, 7, 255, 1000, usize::MAX] {
            for _ in 0..1000 {
                assert!(rng.below(n) < n, "{n}");
            }
        }
        assert_eq!(rng.below(0), 0);
        assert!(rng.chance(1));
        assert!((0..1000).all(|_| rng.bytes(5).len() <= 5));
        let items = [3, 1, 4];
        assert!((0..100).all(|_| items.contains(rng.pick(&items))));
        // Every value of a small range is reached.
        let mut seen = [false; 5];
        (0..200).for_each(|_| seen[rng.below(5)] = true);
        assert!(seen.iter().all(|&s| s));
    }

    #[test]
    fn mutate_never_panics_and_changes_its_input() {
        let mut rng = FuzzRng::new(3);
        let mut changed = 0;
        for len in [0, 1, 2, 3, 8, 9, 100, 2000] {
            let input: Vec<u8> = (0..len).map(|i| i as u8).collect();
            for _ in 0..2000 {
                let out = mutate(&mut rng, &input);
                changed += usize::from(out != input);
                assert!(out.len() <= input.len() + 4 * 512 + 16, "{} from {len}", out.len());
            }
        }
        assert!(changed > 8 * 2000 * 9 / 10, "{changed}");
        let mut empty = Vec::new();
        mutate_once(&mut rng, &mut empty);
        assert!(!empty.is_empty());
    }
}
