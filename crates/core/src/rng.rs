//! Random streams.
//!
//! [`RandomState`] is a bit-exact port of numpy's legacy `np.random.RandomState` (MT19937 with `init_genrand`
//! seeding and `random_sample`'s 53-bit formula), because dm_control draws every initial state from one and
//! `reset(seed)` must reproduce `suite.load(..., task_kwargs={"random": seed}).reset()` to the last bit.
//! [`derive_seed`] gives every component of a run its own named stream from the one root seed.

const N: usize = 624;
const M: usize = 397;
const MATRIX_A: u32 = 0x9908_b0df;
const UPPER_MASK: u32 = 0x8000_0000;
const LOWER_MASK: u32 = 0x7fff_ffff;

/// numpy's `RandomState(seed)` for an integer seed: MT19937 in its legacy seeding. Serialises as its whole state
/// (the 624 key words and the position), so a checkpointed stream continues bit for bit.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(into = "RngSnapshot", try_from = "RngSnapshot")]
pub struct RandomState {
    key: [u32; N],
    pos: usize,
}

/// The serialised form of a [`RandomState`].
#[derive(serde::Serialize, serde::Deserialize)]
struct RngSnapshot {
    key: Vec<u32>,
    pos: usize,
}

impl From<RandomState> for RngSnapshot {
    fn from(r: RandomState) -> Self {
        Self {
            key: r.key.to_vec(),
            pos: r.pos,
        }
    }
}

impl TryFrom<RngSnapshot> for RandomState {
    type Error = String;
    fn try_from(s: RngSnapshot) -> Result<Self, String> {
        let key: [u32; N] = s.key.try_into().map_err(|k: Vec<u32>| {
            format!("a random stream's state has {} key words, not {N}", k.len())
        })?;
        if s.pos > N {
            return Err(format!(
                "a random stream's position {} is past its {N} key words",
                s.pos
            ));
        }
        Ok(Self { key, pos: s.pos })
    }
}

impl RandomState {
    /// `np.random.RandomState(seed)` (numpy's `mt19937_seed`, i.e. Matsumoto and Nishimura's `init_genrand`).
    pub fn new(seed: u32) -> Self {
        let mut key = [0u32; N];
        let mut s = seed;
        for (pos, k) in key.iter_mut().enumerate() {
            *k = s;
            s = 1_812_433_253u32
                .wrapping_mul(s ^ (s >> 30))
                .wrapping_add(pos as u32 + 1);
        }
        Self { key, pos: N }
    }

    fn regenerate(&mut self) {
        let mt = &mut self.key;
        for i in 0..N {
            let y = (mt[i] & UPPER_MASK) | (mt[(i + 1) % N] & LOWER_MASK);
            let mag = if y & 1 == 1 { MATRIX_A } else { 0 };
            mt[i] = mt[(i + M) % N] ^ (y >> 1) ^ mag;
        }
        self.pos = 0;
    }

    /// The next raw 32-bit output (numpy's `mt19937_next32`).
    pub fn next_u32(&mut self) -> u32 {
        if self.pos == N {
            self.regenerate();
        }
        let mut y = self.key[self.pos];
        self.pos += 1;
        y ^= y >> 11;
        y ^= (y << 7) & 0x9d2c_5680;
        y ^= (y << 15) & 0xefc6_0000;
        y ^ (y >> 18)
    }

    /// `random_sample()`: a double in [0, 1) from two 32-bit draws, `((a >> 5) * 2^26 + (b >> 6)) / 2^53`.
    pub fn random_sample(&mut self) -> f64 {
        let a = (self.next_u32() >> 5) as f64;
        let b = (self.next_u32() >> 6) as f64;
        (a * 67_108_864.0 + b) / 9_007_199_254_740_992.0
    }

    /// `uniform(low, high)`: `low + (high - low) * random_sample()`, numpy's `random_uniform`.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        low + (high - low) * self.random_sample()
    }

    /// A standard normal draw by Box-Muller from two `random_sample`s (bsp's own, not numpy's `standard_normal`).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.random_sample();
        let u2 = self.random_sample();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// An index uniform in `0..n`, for choices made by bsp itself (not a port of a numpy method).
    pub fn below(&mut self, n: usize) -> usize {
        assert!(n > 0, "RandomState::below(0)");
        ((self.random_sample() * n as f64) as usize).min(n - 1)
    }
}

/// A 32-bit seed for the stream named `stream` (and `index`, e.g. the env number) of a run with root seed `root`.
///
/// FNV-1a of the name, mixed with the root and index by SplitMix64: distinct names or indices give unrelated
/// seeds, and the mapping never changes between versions or machines.
pub fn derive_seed(root: u64, stream: &str, index: u64) -> u32 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in stream.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    let x = splitmix64(splitmix64(root ^ h) ^ index.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    (x >> 32) as u32
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Raw outputs against the MT19937 reference (`init_genrand(5489)` starts 3499211612, 581869302), doubles
    /// against `np.random.RandomState(0).random_sample(3)` from numpy.
    #[test]
    fn mt19937_matches_reference_outputs() {
        let mut r = RandomState::new(5489);
        assert_eq!(r.next_u32(), 3_499_211_612);
        assert_eq!(r.next_u32(), 581_869_302);
        let mut r = RandomState::new(0);
        let got: Vec<f64> = (0..3).map(|_| r.random_sample()).collect();
        assert_eq!(
            got,
            vec![0.5488135039273248, 0.7151893663724195, 0.6027633760716439]
        );
    }

    #[test]
    fn uniform_matches_numpy() {
        // np.random.RandomState(42).uniform(-np.pi, np.pi)
        let mut r = RandomState::new(42);
        assert_eq!(
            r.uniform(-std::f64::consts::PI, std::f64::consts::PI),
            -0.788287681898749
        );
    }

    #[test]
    fn a_serialised_stream_continues_where_it_stopped() {
        let mut a = RandomState::new(7);
        for _ in 0..1000 {
            a.next_u32();
        }
        let json = serde_json::to_string(&a).unwrap();
        let mut b: RandomState = serde_json::from_str(&json).unwrap();
        for _ in 0..2000 {
            assert_eq!(a.next_u32(), b.next_u32());
        }
        let bad = json.replacen("[", "[1,", 1);
        let err = serde_json::from_str::<RandomState>(&bad).unwrap_err();
        assert!(err.to_string().contains("625 key words"), "{err}");
    }

    #[test]
    fn derived_seeds_differ_by_name_and_index() {
        let a = derive_seed(0, "env", 0);
        assert_ne!(a, derive_seed(0, "env", 1));
        assert_ne!(a, derive_seed(0, "task-cycle", 0));
        assert_ne!(a, derive_seed(1, "env", 0));
        assert_eq!(a, derive_seed(0, "env", 0));
    }
}
