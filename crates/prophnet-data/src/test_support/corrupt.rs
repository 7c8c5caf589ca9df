//! Seeded corruption of file bytes for robustness tests (the corruption tests of the
//! readers, here and in the CLI crate): truncations, bit flips, runs of 0xFF that read
//! as huge lengths, duplicated chunks.

/// xorshift64*: a seeded generator without dependencies.
pub struct Rng(pub u64);

impl Rng {
    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }
}

/// One random corruption of `bytes`: truncate, flip a few bytes, overwrite a run
/// with 0xFF (huge lengths), or duplicate a chunk.
pub fn corrupt(bytes: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut out = bytes.to_vec();
    match rng.below(4) {
        0 => out.truncate(rng.below(bytes.len())),
        1 => {
            for _ in 0..1 + rng.below(8) {
                let at = rng.below(out.len());
                out[at] ^= 1 << rng.below(8);
            }
        }
        2 => {
            let at = rng.below(out.len());
            let end = (at + 1 + rng.below(8)).min(out.len());
            out[at..end].fill(0xFF);
        }
        _ => {
            let at = rng.below(out.len());
            let len = rng.below(64).min(out.len() - at);
            let chunk = out[at..at + len].to_vec();
            out.splice(at..at, chunk);
        }
    }
    out
}
