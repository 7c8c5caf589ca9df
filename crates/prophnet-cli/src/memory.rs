//! Resident memory of this process (Linux `/proc`), for the data benchmark and the
//! training summary: the peak resident set (VmHWM), and a reset of that peak so that
//! one process can measure several phases.

/// Peak resident set size in bytes since start (or the last [`reset_peak_rss`]);
/// `None` where `/proc/self/status` is not available.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Resets the peak to the current resident set (Linux ≥ 4.0); false where unsupported.
pub fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// `1.23 GB`-style text for a byte count, or `n/a`.
pub fn format_bytes(bytes: Option<u64>) -> String {
    match bytes {
        Some(b) if b >= 1 << 30 => format!("{:.2} GB", b as f64 / f64::from(1u32 << 30)),
        Some(b) => format!("{:.0} MB", b as f64 / f64::from(1u32 << 20)),
        None => "n/a".into(),
    }
}
