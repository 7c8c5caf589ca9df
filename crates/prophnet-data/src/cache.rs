//! The on-disk sample cache: featurized samples of a split in a few large shard
//! files, so that later epochs and runs read them sequentially instead of parsing
//! parquet and JSON again, in memory that does not grow with the split.
//!
//! A cache folder holds `shard-<writer>-NNNNN.pns` files (`<writer>`: the writer's
//! clock, process and number, so several processes never pick one name, and names
//! sort by creation). Each shard is written to a temporary name that its writer holds
//! locked, synced and renamed, so a crash leaves only complete shards (an interrupted
//! build resumes from them) and another process removes a temporary file only once
//! its writer is gone. A build holds the folder's build lock (`.build.lock`): a second
//! process building the same cache waits, then finds the first one's shards. A
//! shard is
//! `header | entry … | table | tail`:
//! - header: magic `PNS1`, the cache key (u64);
//! - entry: one scene's samples (count, then per sample its meta as JSON and its
//!   arrays as little-endian f32 / u8), only real neighbours and polylines;
//! - table: per entry its scene key, offset, length, sample count, count of samples
//!   with a future, and an FNV-1a checksum of its bytes;
//! - tail: entry count, table offset, table checksum, magic `PNSE`.
//!
//! Opening reads only the tables. Entries are looked up by scene key (a hash of the
//! scenario parquet's and the map's paths, sizes and modification times), so a
//! changed file is never read stale; the cache key covers the feature config, the
//! target selection and [`crate::features::FEATURIZER_VERSION`]. An entry that fails
//! its checksum or does not decode is reported as [`DataError::Cache`]; the dataset
//! then featurizes the scene again with a warning and writes the new entry back
//! ([`ShardCache::heal`]), so later runs read it again.

use std::collections::HashMap;
use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, RwLock};

use crate::atomic::AtomicFile;
use crate::config::fnv1a;
use crate::error::{DataError, Result};
use crate::features::{AgentSample, SampleMeta};

const SHARD_MAGIC: &[u8; 4] = b"PNS1";
const TAIL_MAGIC: &[u8; 4] = b"PNSE";
const HEADER_BYTES: u64 = 12;
const TAIL_BYTES: u64 = 4 + 8 + 8 + 4;
const TABLE_ROW_BYTES: u64 = 8 + 8 + 8 + 4 + 4 + 8;
/// A table can't claim more entries than this (guards against a corrupt tail).
const MAX_ENTRIES_PER_SHARD: u64 = 1 << 24;

/// Where one scene's samples are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EntryLocation {
    /// Index into [`ShardCache::shard_paths`].
    pub shard: usize,
    pub offset: u64,
    pub length: u64,
    /// Samples of the scene.
    pub samples: u32,
    /// Samples with at least one future step (what training uses).
    pub samples_with_future: u32,
    pub checksum: u64,
}

/// The shards of one cache folder and where each scene's entry is; shared by the
/// clones of a [`ShardCache`] (a healed entry is visible to all of them).
#[derive(Debug, Default)]
struct Index {
    shards: Vec<PathBuf>,
    entries: HashMap<u64, EntryLocation>,
}

impl Index {
    /// Adds a shard's rows: later shards win (they hold the newest featurization).
    fn add(&mut self, path: PathBuf, rows: Vec<(u64, EntryLocation)>) {
        let shard = self.shards.len();
        self.shards.push(path);
        for (scene_key, mut location) in rows {
            location.shard = shard;
            self.entries.insert(scene_key, location);
        }
    }
}

/// The shards of one cache folder, indexed by scene key. Any number of processes
/// may build and read one folder at once: shard names are unique per writer, a
/// writer's temporary file is locked while it writes (and removed by others only
/// once no process holds it), and a build holds the folder's build lock (see
/// [`ShardCache::lock_build`]).
#[derive(Debug, Clone)]
pub struct ShardCache {
    folder: PathBuf,
    key: u64,
    index: Arc<RwLock<Index>>,
    /// Shards that could not be read (reported once, then ignored).
    pub unreadable: Vec<(PathBuf, String)>,
}

/// The file a cache build holds locked (exclusive) while it runs.
pub const BUILD_LOCK_FILE: &str = ".build.lock";

/// A held build lock (released on drop, or when the process ends).
pub struct BuildLock {
    _file: File,
}

fn is_temp_shard(name: &str) -> bool {
    name.starts_with(".shard-") && name.contains(".tmp")
}

fn is_shard(name: &str) -> bool {
    name.starts_with("shard-") && name.ends_with(".pns")
}

impl ShardCache {
    /// Opens (or prepares) the cache folder `folder` for `key`: reads every shard's
    /// table, removes temporary files that no running writer holds (an interrupted
    /// build's), and reports shards that fail their checks in
    /// [`ShardCache::unreadable`] (their scenes are then featurized again).
    pub fn open(folder: &Path, key: u64) -> Result<Self> {
        let mut cache = Self {
            folder: folder.to_path_buf(),
            key,
            index: Arc::default(),
            unreadable: Vec::new(),
        };
        cache.refresh()?;
        Ok(cache)
    }

    /// Reads the folder's shards again (those other processes finished since).
    pub fn refresh(&mut self) -> Result<()> {
        let listing = match std::fs::read_dir(&self.folder) {
            Ok(listing) => listing,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
            Err(e) => return Err(DataError::io(&self.folder, e)),
        };
        let mut shards = Vec::new();
        for entry in listing.filter_map(|e| e.ok()) {
            let path = entry.path();
            let name = entry.file_name().to_string_lossy().into_owned();
            if is_temp_shard(&name) {
                remove_if_abandoned(&path);
            } else if is_shard(&name) {
                shards.push(path);
            }
        }
        // Names sort by creation (a writer's names start with its clock).
        shards.sort();
        let mut index = Index::default();
        self.unreadable.clear();
        for path in shards {
            match read_table(&path, self.key) {
                Ok(rows) => index.add(path, rows),
                Err(message) => self.unreadable.push((path, message)),
            }
        }
        *self.index.write().map_err(|_| poisoned(&self.folder))? = index;
        Ok(())
    }

    /// Takes the folder's build lock, waiting while another process holds it (it
    /// is building the same cache; afterwards [`ShardCache::refresh`] finds its
    /// shards). `waiting` is called once if the lock is taken.
    pub fn lock_build(&self, waiting: &dyn Fn()) -> Result<BuildLock> {
        std::fs::create_dir_all(&self.folder).map_err(|e| DataError::io(&self.folder, e))?;
        let path = self.folder.join(BUILD_LOCK_FILE);
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(|e| DataError::io(&path, e))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                waiting();
                file.lock().map_err(|e| DataError::io(&path, e))?;
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(DataError::io(&path, e)),
        }
        Ok(BuildLock { _file: file })
    }

    pub fn folder(&self) -> &Path {
        &self.folder
    }

    /// The shard files, in the order their entries were indexed.
    pub fn shard_paths(&self) -> Vec<PathBuf> {
        self.index
            .read()
            .map(|index| index.shards.clone())
            .unwrap_or_default()
    }

    /// The entry of a scene, if cached.
    pub fn get(&self, scene_key: u64) -> Option<EntryLocation> {
        self.index.read().ok()?.entries.get(&scene_key).copied()
    }

    /// Number of cached scenes (entries, including ones no scene of the split uses now).
    pub fn len(&self) -> usize {
        self.index.read().map_or(0, |index| index.entries.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Reads and decodes one entry; a checksum or decoding failure is an error
    /// naming the shard.
    pub fn read(&self, location: &EntryLocation) -> Result<Vec<AgentSample>> {
        let path = self
            .index
            .read()
            .map_err(|_| poisoned(&self.folder))?
            .shards
            .get(location.shard)
            .cloned()
            .ok_or_else(|| DataError::Cache {
                path: self.folder.clone(),
                message: format!("no shard {}", location.shard),
            })?;
        let corrupt = |message: String| DataError::Cache {
            path: path.clone(),
            message,
        };
        let mut file = File::open(&path).map_err(|e| DataError::io(&path, e))?;
        file.seek(SeekFrom::Start(location.offset))
            .map_err(|e| DataError::io(&path, e))?;
        let length =
            usize::try_from(location.length).map_err(|_| corrupt("entry too large".into()))?;
        let mut bytes = Vec::new();
        bytes
            .try_reserve_exact(length)
            .map_err(|_| corrupt(format!("entry of {length} bytes does not fit in memory")))?;
        file.take(location.length)
            .read_to_end(&mut bytes)
            .map_err(|e| DataError::io(&path, e))?;
        if bytes.len() != length {
            return Err(corrupt(format!(
                "entry at byte {} is truncated ({} of {length} bytes)",
                location.offset,
                bytes.len()
            )));
        }
        if fnv1a(&bytes) != location.checksum {
            return Err(corrupt(format!(
                "entry at byte {} fails its checksum",
                location.offset
            )));
        }
        let samples = decode_entry(&bytes).map_err(corrupt)?;
        if samples.len() != location.samples as usize {
            return Err(corrupt(format!(
                "entry at byte {} holds {} samples, its table says {}",
                location.offset,
                samples.len(),
                location.samples
            )));
        }
        Ok(samples)
    }

    /// A writer that appends new shards to this folder (names of its own).
    pub fn writer(&self, max_shard_bytes: u64) -> Result<ShardWriter> {
        std::fs::create_dir_all(&self.folder).map_err(|e| DataError::io(&self.folder, e))?;
        static WRITERS: AtomicUsize = AtomicUsize::new(0);
        let clock = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let writer_id = format!(
            "{clock:020}-{:08x}-{}",
            std::process::id(),
            WRITERS.fetch_add(1, Ordering::Relaxed)
        );
        Ok(ShardWriter {
            folder: self.folder.clone(),
            key: self.key,
            writer_id,
            next_index: 0,
            max_shard_bytes: max_shard_bytes.max(1),
            open: None,
        })
    }

    /// Registers a finished shard (from [`ShardWriter::finish_shard`]).
    pub fn add_shard(&self, finished: FinishedShard) {
        if let Ok(mut index) = self.index.write() {
            index.add(finished.path, finished.rows);
        }
    }

    /// Writes a scene's samples back as a shard of their own (a corrupt entry
    /// featurized again): later runs read it instead of featurizing again.
    pub fn heal(&self, scene_key: u64, samples: &[AgentSample]) -> Result<()> {
        let mut writer = self.writer(u64::MAX)?;
        writer.append(scene_key, samples)?;
        if let Some(finished) = writer.finish_shard()? {
            self.add_shard(finished);
        }
        Ok(())
    }

    /// Total bytes of the shard files.
    pub fn size_bytes(&self) -> u64 {
        self.shard_paths()
            .iter()
            .filter_map(|p| std::fs::metadata(p).ok())
            .map(|m| m.len())
            .sum()
    }
}

fn poisoned(folder: &Path) -> DataError {
    DataError::Cache {
        path: folder.to_path_buf(),
        message: "the cache index lock is poisoned".into(),
    }
}

/// Removes a temporary shard file when no process holds its lock (its writer is
/// gone: killed, or failed); one a running writer holds is left alone.
fn remove_if_abandoned(path: &Path) {
    let Ok(file) = std::fs::OpenOptions::new().read(true).open(path) else {
        return;
    };
    if file.try_lock().is_ok() {
        let _ = std::fs::remove_file(path);
    }
}

/// A shard written to completion: its path and table.
#[derive(Debug)]
pub struct FinishedShard {
    pub path: PathBuf,
    pub rows: Vec<(u64, EntryLocation)>,
}

struct OpenShard {
    path: PathBuf,
    out: BufWriter<AtomicFile>,
    at: u64,
    rows: Vec<(u64, EntryLocation)>,
}

/// Appends entries to shard files of at most `max_shard_bytes` (a shard is closed
/// after the entry that crosses it).
pub struct ShardWriter {
    folder: PathBuf,
    key: u64,
    /// Unique to this writer: its shards' names never collide with another's.
    writer_id: String,
    next_index: usize,
    max_shard_bytes: u64,
    open: Option<OpenShard>,
}

impl ShardWriter {
    /// Adds one scene's samples; returns the shard that this entry completed, if any.
    pub fn append(
        &mut self,
        scene_key: u64,
        samples: &[AgentSample],
    ) -> Result<Option<FinishedShard>> {
        if self.open.is_none() {
            let name = format!("shard-{}-{:05}.pns", self.writer_id, self.next_index);
            self.next_index += 1;
            let path = self.folder.join(&name);
            let file = AtomicFile::create(&path).map_err(|e| DataError::io(&path, e))?;
            // Held until the shard is renamed (or this process ends): others leave
            // the temporary file alone meanwhile.
            file.file()
                .lock()
                .map_err(|e| DataError::io(file.temp_path(), e))?;
            let mut out = BufWriter::with_capacity(1 << 20, file);
            let mut header = Vec::with_capacity(HEADER_BYTES as usize);
            header.extend_from_slice(SHARD_MAGIC);
            header.extend_from_slice(&self.key.to_le_bytes());
            out.write_all(&header)
                .map_err(|e| DataError::io(&path, e))?;
            self.open = Some(OpenShard {
                path,
                out,
                at: HEADER_BYTES,
                rows: Vec::new(),
            });
        }
        let shard = self.open.as_mut().expect("a shard is open");
        let bytes = encode_entry(samples);
        shard
            .out
            .write_all(&bytes)
            .map_err(|e| DataError::io(&shard.path, e))?;
        let with_future = samples.iter().filter(|s| s.has_future()).count();
        shard.rows.push((
            scene_key,
            EntryLocation {
                shard: 0,
                offset: shard.at,
                length: bytes.len() as u64,
                samples: samples.len() as u32,
                samples_with_future: with_future as u32,
                checksum: fnv1a(&bytes),
            },
        ));
        shard.at += bytes.len() as u64;
        if shard.at >= self.max_shard_bytes {
            return self.finish_shard();
        }
        Ok(None)
    }

    /// Writes the open shard's table, syncs it to disk and renames it into place.
    pub fn finish_shard(&mut self) -> Result<Option<FinishedShard>> {
        let Some(mut shard) = self.open.take() else {
            return Ok(None);
        };
        let mut table = Vec::with_capacity(shard.rows.len() * TABLE_ROW_BYTES as usize);
        for (scene_key, location) in &shard.rows {
            table.extend_from_slice(&scene_key.to_le_bytes());
            table.extend_from_slice(&location.offset.to_le_bytes());
            table.extend_from_slice(&location.length.to_le_bytes());
            table.extend_from_slice(&location.samples.to_le_bytes());
            table.extend_from_slice(&location.samples_with_future.to_le_bytes());
            table.extend_from_slice(&location.checksum.to_le_bytes());
        }
        let mut tail = Vec::with_capacity(TAIL_BYTES as usize);
        tail.extend_from_slice(&(shard.rows.len() as u32).to_le_bytes());
        tail.extend_from_slice(&shard.at.to_le_bytes());
        tail.extend_from_slice(&fnv1a(&table).to_le_bytes());
        tail.extend_from_slice(TAIL_MAGIC);
        let path = shard.path.clone();
        (|| -> std::io::Result<()> {
            shard.out.write_all(&table)?;
            shard.out.write_all(&tail)?;
            let file = shard.out.into_inner().map_err(|e| e.into_error())?;
            file.commit()
        })()
        .map_err(|e| DataError::io(&path, e))?;
        Ok(Some(FinishedShard {
            path: shard.path,
            rows: shard.rows,
        }))
    }
}

fn read_table(path: &Path, key: u64) -> std::result::Result<Vec<(u64, EntryLocation)>, String> {
    let mut file = File::open(path).map_err(|e| e.to_string())?;
    let size = file.metadata().map_err(|e| e.to_string())?.len();
    if size < HEADER_BYTES + TAIL_BYTES {
        return Err("too short to be a shard".into());
    }
    let mut header = [0u8; HEADER_BYTES as usize];
    file.read_exact(&mut header).map_err(|e| e.to_string())?;
    if &header[..4] != SHARD_MAGIC {
        return Err("not a ProphNet cache shard".into());
    }
    if u64::from_le_bytes(header[4..12].try_into().expect("8 bytes")) != key {
        return Err("made with another feature config or featurizer version".into());
    }
    let mut tail = [0u8; TAIL_BYTES as usize];
    file.seek(SeekFrom::Start(size - TAIL_BYTES))
        .map_err(|e| e.to_string())?;
    file.read_exact(&mut tail).map_err(|e| e.to_string())?;
    if &tail[20..24] != TAIL_MAGIC {
        return Err("no table at the end (an incomplete shard)".into());
    }
    let count = u64::from(u32::from_le_bytes(tail[0..4].try_into().expect("4 bytes")));
    let table_offset = u64::from_le_bytes(tail[4..12].try_into().expect("8 bytes"));
    let checksum = u64::from_le_bytes(tail[12..20].try_into().expect("8 bytes"));
    // Checked: the tail's numbers come from the file and may be anything.
    let table_end = count
        .checked_mul(TABLE_ROW_BYTES)
        .and_then(|table| table_offset.checked_add(table))
        .and_then(|end| end.checked_add(TAIL_BYTES));
    if count > MAX_ENTRIES_PER_SHARD || table_offset < HEADER_BYTES || table_end != Some(size) {
        return Err("its table does not match the file size".into());
    }
    let mut table = vec![0u8; (count * TABLE_ROW_BYTES) as usize];
    file.seek(SeekFrom::Start(table_offset))
        .map_err(|e| e.to_string())?;
    file.read_exact(&mut table).map_err(|e| e.to_string())?;
    if fnv1a(&table) != checksum {
        return Err("its table fails its checksum".into());
    }
    let mut rows = Vec::with_capacity(count as usize);
    for row in table.chunks_exact(TABLE_ROW_BYTES as usize) {
        let u64_at = |i: usize| u64::from_le_bytes(row[i..i + 8].try_into().expect("8 bytes"));
        let u32_at = |i: usize| u32::from_le_bytes(row[i..i + 4].try_into().expect("4 bytes"));
        let location = EntryLocation {
            shard: 0,
            offset: u64_at(8),
            length: u64_at(16),
            samples: u32_at(24),
            samples_with_future: u32_at(28),
            checksum: u64_at(32),
        };
        let end = location.offset.checked_add(location.length);
        if location.offset < HEADER_BYTES || end.is_none_or(|e| e > table_offset) {
            return Err("an entry lies outside the shard".into());
        }
        rows.push((u64_at(0), location));
    }
    Ok(rows)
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

/// Serializes one scene's samples (meta as JSON, arrays as little-endian f32 / u8).
pub fn encode_entry(samples: &[AgentSample]) -> Vec<u8> {
    let mut out = Vec::new();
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

/// Inverse of [`encode_entry`]. Checks the lengths of every array against each other
/// (a sample that decodes is one that batching accepts).
pub fn decode_entry(bytes: &[u8]) -> std::result::Result<Vec<AgentSample>, String> {
    let mut r = Reader { bytes, at: 0 };
    let count = r.u32()?;
    let mut samples = Vec::with_capacity(count.min(1024));
    for _ in 0..count {
        let meta: SampleMeta =
            serde_json::from_slice(&r.bytes()?).map_err(|e| format!("bad sample meta: {e}"))?;
        let sample = AgentSample {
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
        };
        sample.check_consistent()?;
        samples.push(sample);
    }
    if r.at != bytes.len() {
        return Err("trailing bytes after the last sample".into());
    }
    Ok(samples)
}
