//! Every fuzz target on stable, in every test run: its seeds, inputs the fuzzer found
//! (`fuzz/regressions/<target>/`), and deterministic mutations of the seeds (bit flips,
//! byte overwrites, truncations, insertions, splices), a few thousand per target. Not
//! coverage-guided like `scripts/fuzz.sh`, but it keeps every target compiling, running,
//! and free of the bugs already found.

use std::path::PathBuf;

/// xorshift64*: deterministic, no dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

fn mutate(seed: &[u8], other: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut v = seed.to_vec();
    for _ in 0..1 + rng.below(4) {
        if v.is_empty() {
            v.push(rng.next() as u8);
            continue;
        }
        let i = rng.below(v.len());
        match rng.below(6) {
            0 => v[i] ^= 1 << rng.below(8),
            1 => v[i] = [0, 1, 0x7f, 0x80, 0xff][rng.below(5)],
            2 => v.truncate(i),
            3 => v.insert(i, rng.next() as u8),
            4 => {
                // splice in a run of another seed
                let j = rng.below(other.len());
                let n = rng.below(16).min(other.len() - j);
                v.splice(i..i, other[j..j + n].iter().copied());
            }
            _ => {
                // a little-endian number overwritten with an edge value (lengths, counts)
                let edge: u32 = [0, 1, u32::MAX, 1 << 31, 4096][rng.below(5)];
                for (k, b) in edge.to_le_bytes().iter().enumerate() {
                    if let Some(x) = v.get_mut(i + k) {
                        *x = *b;
                    }
                }
            }
        }
    }
    v
}

fn regressions(name: &str) -> Vec<Vec<u8>> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../fuzz/regressions")
        .join(name);
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Vec::new();
    };
    entries
        .map(|e| std::fs::read(e.unwrap().path()).unwrap())
        .collect()
}

#[test]
fn every_target_survives_its_seeds_regressions_and_mutations() {
    for &(name, target) in rci_fuzz::TARGETS {
        let seeds = rci_fuzz::seeds::seeds(name);
        assert!(!seeds.is_empty(), "{name} has no seeds");
        for s in seeds.iter().chain(&regressions(name)) {
            target(s);
        }
        // the Parquet target writes a file per input: fewer of those
        let n = if name == "parquet" { 300 } else { 3000 };
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15 ^ name.len() as u64);
        for k in 0..n {
            let seed = &seeds[k % seeds.len()];
            let other = &seeds[rng.below(seeds.len())];
            let input = mutate(seed, other, &mut rng);
            target(&input);
        }
    }
}
