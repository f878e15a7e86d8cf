//! How much memory this machine has free, to refuse an allocation no machine here can make
//! (a damaged file's declared size, a buffer size typo) with a message instead of an abort.

/// `MemAvailable` of /proc/meminfo in bytes, where there is one (Linux).
pub fn available() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Bytes as GiB with one decimal, for messages.
pub fn gib(bytes: u64) -> String {
    format!("{:.1} GiB", bytes as f64 / (1u64 << 30) as f64)
}

/// Refuses an array whose declared shape needs more memory than the machine has available
/// (a damaged or hostile file's header), naming the file and field.
pub(crate) fn check_declared(
    path: &std::path::Path,
    name: &str,
    shape: &[usize],
    bytes_per_value: u64,
) -> crate::Result<()> {
    let err = |what: String| crate::DataError::Field {
        path: path.to_path_buf(),
        field: name.to_string(),
        what,
    };
    let values = shape.iter().try_fold(1u64, |n, &d| n.checked_mul(d as u64));
    match (
        values.and_then(|v| v.checked_mul(bytes_per_value)),
        available(),
    ) {
        (None, _) => Err(err(format!("declares shape {shape:?}, too large to count"))),
        (Some(b), Some(h)) if b > h => Err(err(format!(
            "declares shape {shape:?} ({}), more than this machine has available ({}): a damaged file?",
            gib(b),
            gib(h)
        ))),
        _ => Ok(()),
    }
}
