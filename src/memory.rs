//! `--max-memory`: the budget's spellings on the command line.

/// A memory budget as the user wrote it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MemoryLimit {
    /// A byte count.
    Bytes(u64),
    /// A percentage of physical memory.
    Share(u8),
    /// No limit.
    Unlimited,
}

impl MemoryLimit {
    /// The budget in bytes given the machine's physical memory (`None`: unlimited, also
    /// for a share when the physical memory is unknown).
    pub fn bytes(self, physical: Option<u64>) -> Option<u64> {
        match self {
            MemoryLimit::Bytes(b) => Some(b),
            MemoryLimit::Share(p) => physical.map(|m| m / 100 * p as u64),
            MemoryLimit::Unlimited => None,
        }
    }
}

/// Parses `512M`, `8G`, `1.5GiB`, `4096` (bytes), `50%` or `none`. Units are binary
/// (K = 1024); `B`, `iB` and `b` after the unit are accepted.
pub fn parse_memory(s: &str) -> Result<MemoryLimit, String> {
    let t = s.trim();
    if t.eq_ignore_ascii_case("none") {
        return Ok(MemoryLimit::Unlimited);
    }
    if let Some(p) = t.strip_suffix('%') {
        return match p.trim().parse::<u8>() {
            Ok(p) if (1..=100).contains(&p) => Ok(MemoryLimit::Share(p)),
            _ => Err(format!("{s:?}: a share is 1% to 100%")),
        };
    }
    let lower = t.to_ascii_lowercase();
    let body = lower
        .strip_suffix("ib")
        .or_else(|| lower.strip_suffix('b'))
        .unwrap_or(&lower);
    let (num, shift) = match body.chars().last() {
        Some('k') => (&body[..body.len() - 1], 10),
        Some('m') => (&body[..body.len() - 1], 20),
        Some('g') => (&body[..body.len() - 1], 30),
        Some('t') => (&body[..body.len() - 1], 40),
        _ => (body, 0),
    };
    let v: f64 = num
        .trim()
        .parse()
        .map_err(|_| format!("{s:?} is not a size (512M, 8G, 50% or none)"))?;
    let bytes = v * (1u64 << shift) as f64;
    if !(bytes.is_finite() && bytes >= 1.0 && bytes < u64::MAX as f64) {
        return Err(format!("{s:?} is not a usable budget"));
    }
    Ok(MemoryLimit::Bytes(bytes as u64))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_shares_and_none() {
        assert_eq!(parse_memory("512M"), Ok(MemoryLimit::Bytes(512 << 20)));
        assert_eq!(parse_memory("1.5GiB"), Ok(MemoryLimit::Bytes(3 << 29)));
        assert_eq!(parse_memory("8g"), Ok(MemoryLimit::Bytes(8 << 30)));
        assert_eq!(parse_memory("4096"), Ok(MemoryLimit::Bytes(4096)));
        assert_eq!(parse_memory("50%"), Ok(MemoryLimit::Share(50)));
        assert_eq!(parse_memory("none"), Ok(MemoryLimit::Unlimited));
        assert!(parse_memory("0%").is_err());
        assert!(parse_memory("lots").is_err());
        assert!(parse_memory("-3G").is_err());
        assert_eq!(MemoryLimit::Share(50).bytes(Some(1000)), Some(500));
        assert_eq!(MemoryLimit::Share(50).bytes(None), None);
    }
}
