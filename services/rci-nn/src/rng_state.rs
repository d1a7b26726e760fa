//! A ChaCha8 stream's exact position in a checkpoint's `state.json`, shared by every learner
//! whose resume must be bit-exact (BCQ-L, BC).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Seed, stream and word position of a [`ChaCha8Rng`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    /// The 32-byte ChaCha seed, hex.
    pub seed_hex: String,
    pub stream: u64,
    /// The word position (u128, as a decimal string: JSON numbers cannot hold it).
    pub word_pos: String,
}

impl RngState {
    pub fn capture(rng: &ChaCha8Rng) -> Self {
        Self {
            seed_hex: rng.get_seed().iter().map(|b| format!("{b:02x}")).collect(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    /// The stream at the recorded position; the error names the field that is malformed.
    pub fn restore(&self) -> Result<ChaCha8Rng, String> {
        let hex = &self.seed_hex;
        // ASCII first: slicing a multi-byte character would panic
        if hex.len() != 64 || !hex.is_ascii() {
            return Err("rng seed must be 32 bytes of hex".into());
        }
        let mut seed = [0u8; 32];
        for (i, b) in seed.iter_mut().enumerate() {
            *b = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16)
                .map_err(|e| format!("rng seed: {e}"))?;
        }
        let mut r = ChaCha8Rng::from_seed(seed);
        r.set_stream(self.stream);
        r.set_word_pos(
            self.word_pos
                .parse()
                .map_err(|e| format!("rng word_pos: {e}"))?,
        );
        Ok(r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::RngCore;

    #[test]
    fn a_stream_resumes_where_it_was_captured() {
        let mut a = ChaCha8Rng::seed_from_u64(7);
        a.set_stream(3);
        for _ in 0..5 {
            a.next_u32();
        }
        let s = RngState::capture(&a);
        let json = serde_json::to_string(&s).unwrap();
        let mut b = serde_json::from_str::<RngState>(&json)
            .unwrap()
            .restore()
            .unwrap();
        assert_eq!(a.next_u64(), b.next_u64());
    }

    #[test]
    fn malformed_fields_are_named() {
        let ok = RngState::capture(&ChaCha8Rng::seed_from_u64(1));
        let bad_seed = RngState {
            seed_hex: "é".repeat(32),
            ..ok.clone()
        };
        assert!(bad_seed.restore().unwrap_err().contains("rng seed"));
        let bad_pos = RngState {
            word_pos: "x".into(),
            ..ok
        };
        assert!(bad_pos.restore().unwrap_err().contains("word_pos"));
    }
}
