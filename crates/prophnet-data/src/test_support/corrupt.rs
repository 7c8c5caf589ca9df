//! Seeded corruption of file bytes for robustness tests (the corruption tests of the
//! readers, here and in the CLI crate): truncations, bit flips, runs of 0xFF that read
//! as huge lengths, duplicated chunks, extreme 64-bit values (0, 2⁶³, u64::MAX …) over
//! fields — often in a file's last bytes, where footers and tails keep their offsets —
//! and, for text formats, numbers replaced by edge cases (signed zeros, huge, NaN).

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

/// 64-bit values that break offset and length arithmetic.
const EXTREME: [u64; 6] = [u64::MAX, u64::MAX - 11, 1 << 63, (1 << 63) - 1, 0, 1 << 32];

/// One random corruption of `bytes`: truncate, flip a few bytes, overwrite a run
/// with 0xFF (huge lengths), duplicate a chunk, or write an extreme 64-bit value over
/// 8 bytes (half the time at 4 + 8·j bytes before the end: a tail's fields).
pub fn corrupt(bytes: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut out = bytes.to_vec();
    if out.len() >= 8 && rng.below(5) == 4 {
        let value = EXTREME[rng.below(EXTREME.len())].to_le_bytes();
        let from_end = 4 + 8 * (1 + rng.below(3));
        let at = if rng.below(2) == 0 && out.len() >= from_end {
            out.len() - from_end
        } else {
            rng.below(out.len() - 7)
        };
        out[at..at + 8].copy_from_slice(&value);
        return out;
    }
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

/// Numbers a text reader must survive.
const EDGE_NUMBERS: [&str; 12] = [
    "-0",
    "0",
    "-0.0",
    "+0",
    "1e400",
    "-1e400",
    "NaN",
    "inf",
    "-inf",
    "1e-320",
    "4294967296",
    "",
];

/// One random corruption of a text file's fields (comma-, newline- or quote-separated
/// tokens): a field replaced by an edge-case number, or, sometimes, a byte-level
/// [`corrupt`].
pub fn corrupt_text(bytes: &[u8], rng: &mut Rng) -> Vec<u8> {
    if rng.below(4) == 0 {
        return corrupt(bytes, rng);
    }
    let text = String::from_utf8_lossy(bytes);
    let fields: Vec<(usize, usize)> = {
        let mut spans = Vec::new();
        let mut start = 0;
        for (i, c) in text.char_indices() {
            if matches!(c, ',' | '\n' | '"' | ':' | '[' | ']') {
                if i > start {
                    spans.push((start, i));
                }
                start = i + c.len_utf8();
            }
        }
        spans
    };
    if fields.is_empty() {
        return corrupt(bytes, rng);
    }
    let mut out = text.into_owned();
    for _ in 0..1 + rng.below(3) {
        let (start, end) = fields[rng.below(fields.len())];
        if end <= out.len() {
            let replacement = EDGE_NUMBERS[rng.below(EDGE_NUMBERS.len())];
            out.replace_range(start..end, &format!("{replacement:>width$}", width = 0));
            // Later spans moved; stop after a length change.
            if replacement.len() != end - start {
                break;
            }
        }
    }
    out.into_bytes()
}
