//! A compact on-disk cache of featurized samples: one small binary file per
//! scenario, keyed by the scenario file (path, size, modification time) and the
//! feature config's fingerprint, so that later epochs and runs skip parsing.
//!
//! Only real neighbours and polylines are stored (no padding), masks as bytes.
//! Files are written to a temporary name and renamed: a crash never leaves a
//! half-written entry, and a corrupt entry is reported, not trusted.

use std::path::{Path, PathBuf};

use crate::config::fnv1a;
use crate::error::{DataError, Result};
use crate::features::{AgentSample, SampleMeta};

const MAGIC: &[u8; 4] = b"PNC1";

/// A cache folder for one feature config.
#[derive(Debug, Clone)]
pub struct SampleCache {
    folder: PathBuf,
    fingerprint: u64,
}

impl SampleCache {
    /// `root/<config fingerprint>/`; created on first write.
    pub fn new(root: &Path, config_fingerprint: u64) -> Self {
        Self {
            folder: root.join(format!("{config_fingerprint:016x}")),
            fingerprint: config_fingerprint,
        }
    }

    pub fn folder(&self) -> &Path {
        &self.folder
    }

    /// The cache file of a scenario parquet (depends on its path, size and mtime).
    pub fn entry_path(&self, scenario_parquet: &Path, selection_tag: &str) -> PathBuf {
        let (size, modified) = std::fs::metadata(scenario_parquet)
            .map(|m| {
                let modified = m
                    .modified()
                    .ok()
                    .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                    .map_or(0, |d| d.as_nanos());
                (m.len(), modified)
            })
            .unwrap_or((0, 0));
        let key = format!(
            "{}|{size}|{modified}|{selection_tag}",
            scenario_parquet.display()
        );
        self.folder
            .join(format!("{:016x}.bin", fnv1a(key.as_bytes())))
    }

    /// Reads an entry; `Ok(None)` when absent.
    pub fn load(&self, entry: &Path) -> Result<Option<Vec<AgentSample>>> {
        match std::fs::read(entry) {
            Ok(bytes) => decode_samples(&bytes, self.fingerprint)
                .map(Some)
                .map_err(|message| DataError::Cache {
                    path: entry.to_path_buf(),
                    message,
                }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(DataError::io(entry, e)),
        }
    }

    /// Writes an entry atomically.
    pub fn store(&self, entry: &Path, samples: &[AgentSample]) -> Result<()> {
        std::fs::create_dir_all(&self.folder).map_err(|e| DataError::io(&self.folder, e))?;
        crate::atomic::write_atomic(entry, &encode_samples(samples, self.fingerprint))
            .map_err(|e| DataError::io(entry, e))
    }

    /// Total size of the cache folder in bytes.
    pub fn size_bytes(&self) -> u64 {
        std::fs::read_dir(&self.folder)
            .map(|entries| {
                entries
                    .filter_map(|e| e.ok()?.metadata().ok())
                    .map(|m| m.len())
                    .sum()
            })
            .unwrap_or(0)
    }
}

fn put_u32(out: &mut Vec<u8>, value: usize) {
    out.extend_from_slice(&(value as u32).to_le_bytes());
}

fn put_f32s(out: &mut Vec<u8>, values: &[f32]) {
    put_u32(out, values.len());
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

fn put_bytes(out: &mut Vec<u8>, values: &[u8]) {
    put_u32(out, values.len());
    out.extend_from_slice(values);
}

/// Serializes samples (meta as JSON, arrays as little-endian f32 / u8).
pub fn encode_samples(samples: &[AgentSample], fingerprint: u64) -> Vec<u8> {
    let mut out = Vec::new();
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&fingerprint.to_le_bytes());
    put_u32(&mut out, samples.len());
    for s in samples {
        let meta = serde_json::to_vec(&s.meta).expect("meta serializes");
        put_bytes(&mut out, &meta);
        put_f32s(&mut out, &s.history);
        put_bytes(&mut out, &s.history_mask);
        put_f32s(&mut out, &s.neighbors);
        put_bytes(&mut out, &s.neighbor_mask);
        put_bytes(&mut out, &s.neighbor_types);
        put_f32s(&mut out, &s.polylines);
        put_bytes(&mut out, &s.polyline_kinds);
        put_bytes(&mut out, &s.polyline_lane_types);
        put_bytes(&mut out, &s.polyline_marks);
        put_bytes(&mut out, &s.polyline_intersections);
        put_f32s(&mut out, &s.polyline_points);
        put_f32s(&mut out, &s.future);
        put_bytes(&mut out, &s.future_mask);
    }
    out
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> std::result::Result<&[u8], String> {
        let end = self.at.checked_add(n).ok_or("length overflow")?;
        let slice = self.bytes.get(self.at..end).ok_or("truncated entry")?;
        self.at = end;
        Ok(slice)
    }
    fn u32(&mut self) -> std::result::Result<usize, String> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
    }
    fn bytes(&mut self) -> std::result::Result<Vec<u8>, String> {
        let n = self.u32()?;
        Ok(self.take(n)?.to_vec())
    }
    fn f32s(&mut self) -> std::result::Result<Vec<f32>, String> {
        let n = self.u32()?;
        let raw = self.take(n.checked_mul(4).ok_or("length overflow")?)?;
        Ok(raw
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
}

/// Inverse of [`encode_samples`]; checks the magic and the config fingerprint.
pub fn decode_samples(
    bytes: &[u8],
    fingerprint: u64,
) -> std::result::Result<Vec<AgentSample>, String> {
    let mut r = Reader { bytes, at: 0 };
    if r.take(4)? != MAGIC {
        return Err("not a ProphNet cache entry".into());
    }
    let stored = r.take(8)?;
    let stored = u64::from_le_bytes(stored.try_into().map_err(|_| "bad header")?);
    if stored != fingerprint {
        return Err("made with another feature config".into());
    }
    let count = r.u32()?;
    let mut samples = Vec::with_capacity(count.min(1024));
    for _ in 0..count {
        let meta: SampleMeta =
            serde_json::from_slice(&r.bytes()?).map_err(|e| format!("bad sample meta: {e}"))?;
        samples.push(AgentSample {
            meta,
            history: r.f32s()?,
            history_mask: r.bytes()?,
            neighbors: r.f32s()?,
            neighbor_mask: r.bytes()?,
            neighbor_types: r.bytes()?,
            polylines: r.f32s()?,
            polyline_kinds: r.bytes()?,
            polyline_lane_types: r.bytes()?,
            polyline_marks: r.bytes()?,
            polyline_intersections: r.bytes()?,
            polyline_points: r.f32s()?,
            future: r.f32s()?,
            future_mask: r.bytes()?,
        });
    }
    if r.at != bytes.len() {
        return Err("trailing bytes after the last sample".into());
    }
    Ok(samples)
}
