//! The process-wide memory budget (`--max-memory`).
//!
//! A model from a stranger can declare gigabytes of weights or a chain of huge
//! activations; Trellis refuses such a model with the figure it would have needed instead
//! of being killed by the kernel's out-of-memory handler. The command line sets the budget
//! once, before any model is read; the importer (declared initialiser sizes), constant
//! folding (folded constants) and the interpreter (constants, peak activations and kernel
//! scratch of a run) each compare what they are about to allocate with it. No budget set
//! means no limit (library use).

use std::sync::atomic::{AtomicU64, Ordering};

static BUDGET: AtomicU64 = AtomicU64::new(0);

/// Sets the budget in bytes (`None`: unlimited).
pub fn set_memory_budget(bytes: Option<u64>) {
    BUDGET.store(bytes.unwrap_or(0), Ordering::Relaxed);
}

/// The budget in bytes, if one is set.
pub fn memory_budget() -> Option<u64> {
    match BUDGET.load(Ordering::Relaxed) {
        0 => None,
        b => Some(b),
    }
}

/// A byte count in binary units with one decimal (`1.5 GiB`, `12.0 MiB`, `512 B`).
pub fn human_bytes(b: u64) -> String {
    const UNITS: [&str; 4] = ["KiB", "MiB", "GiB", "TiB"];
    if b < 1024 {
        return format!("{b} B");
    }
    let mut v = b as f64 / 1024.0;
    let mut u = 0;
    while v >= 1024.0 && u < UNITS.len() - 1 {
        v /= 1024.0;
        u += 1;
    }
    format!("{v:.1} {}", UNITS[u])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_print_in_binary_units() {
        assert_eq!(human_bytes(512), "512 B");
        assert_eq!(human_bytes(1536), "1.5 KiB");
        assert_eq!(human_bytes(3 << 30), "3.0 GiB");
    }
}
