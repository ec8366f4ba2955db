//! A small, seeded, portable PRNG: PCG64 (XSL-RR 128/64, O'Neill 2014), the generator behind
//! numpy's `PCG64`.
//!
//! Same seed, same numbers, on every platform and release: the stream is fixed by this file,
//! not by a dependency's version. `Pcg64::new(seed)` expands a u64 seed with SplitMix64 into
//! the 128-bit state and stream increment; `Pcg64::from_state` takes them directly (as numpy's
//! `PCG64().state` reports them).

const MULTIPLIER: u128 = 0x2360_ED05_1FC6_5DA4_4385_DF64_9FCC_F645;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pcg64 {
    state: u128,
    inc: u128,
}

fn splitmix64(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

impl Pcg64 {
    /// A generator seeded from one u64 (SplitMix64 expansion, then PCG's seeding procedure).
    pub fn new(seed: u64) -> Self {
        let mut sm = seed;
        let s = (u128::from(splitmix64(&mut sm)) << 64) | u128::from(splitmix64(&mut sm));
        let i = (u128::from(splitmix64(&mut sm)) << 64) | u128::from(splitmix64(&mut sm));
        let mut rng = Self {
            state: 0,
            inc: (i << 1) | 1,
        };
        rng.step();
        rng.state = rng.state.wrapping_add(s);
        rng.step();
        rng
    }

    /// A generator with this exact state and increment (the increment is forced odd).
    pub fn from_state(state: u128, inc: u128) -> Self {
        Self {
            state,
            inc: inc | 1,
        }
    }

    #[inline]
    fn step(&mut self) {
        self.state = self.state.wrapping_mul(MULTIPLIER).wrapping_add(self.inc);
    }

    /// The next 64 random bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.step();
        let rot = (self.state >> 122) as u32;
        let xored = ((self.state >> 64) as u64) ^ (self.state as u64);
        xored.rotate_right(rot)
    }

    /// Uniform in `[0, 1)` with 53 random bits.
    #[inline]
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform integer in `[0, n)` without modulo bias (Lemire's method); 0 for `n == 0`.
    pub fn next_below(&mut self, n: u64) -> u64 {
        if n == 0 {
            return 0;
        }
        let threshold = n.wrapping_neg() % n;
        loop {
            let m = u128::from(self.next_u64()) * u128::from(n);
            if (m as u64) >= threshold {
                return (m >> 64) as u64;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// numpy: `g = np.random.PCG64(); g.state = {"bit_generator": "PCG64", "state":
    /// {"state": 12345, "inc": 6789 | 1}, "has_uint32": 0, "uinteger": 0}`,
    /// then `g.random_raw(3)`.
    #[test]
    fn matches_numpy_pcg64_stream() {
        let mut rng = Pcg64::from_state(12345, 6789);
        let got: Vec<u64> = (0..3).map(|_| rng.next_u64()).collect();
        assert_eq!(got, NUMPY_RAW.to_vec());
    }

    const NUMPY_RAW: [u64; 3] = [
        14_264_735_005_615_771_451,
        14_793_242_084_762_652_198,
        12_721_021_459_109_003_447,
    ];

    #[test]
    fn same_seed_same_numbers() {
        let a: Vec<u64> = {
            let mut r = Pcg64::new(7);
            (0..5).map(|_| r.next_u64()).collect()
        };
        let b: Vec<u64> = {
            let mut r = Pcg64::new(7);
            (0..5).map(|_| r.next_u64()).collect()
        };
        let c: Vec<u64> = {
            let mut r = Pcg64::new(8);
            (0..5).map(|_| r.next_u64()).collect()
        };
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn floats_and_bounded_integers_stay_in_range() {
        let mut r = Pcg64::new(1);
        let mut counts = [0usize; 5];
        for _ in 0..10_000 {
            let f = r.next_f64();
            assert!((0.0..1.0).contains(&f));
            counts[r.next_below(5) as usize] += 1;
        }
        assert!(
            counts.iter().all(|&c| (1700..2300).contains(&c)),
            "{counts:?}"
        );
        assert_eq!(r.next_below(0), 0);
    }
}
